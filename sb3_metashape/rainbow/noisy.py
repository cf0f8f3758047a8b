"""Factorised Gaussian noisy layers (Fortunato et al. 2018, "Noisy Networks for Exploration")."""

import math

import torch as th
from torch import nn
from torch.nn import functional as F


def scaled_noise(size: int, device: th.device) -> th.Tensor:
    """
    Sample the factorised-noise vector ``f(x) = sgn(x) * sqrt(|x|)`` with ``x ~ N(0, 1)``.

    :param size: Number of entries
    :param device: Device of the returned tensor
    :return: Tensor of shape ``(size,)``
    """
    x = th.randn(size, device=device)
    return x.sign() * x.abs().sqrt()


class NoisyLinear(nn.Module):
    """
    Linear layer with factorised Gaussian parameter noise:
    ``y = (mu_w + sigma_w * (eps_out eps_in^T)) x + mu_b + sigma_b * eps_out``.

    The noise sample ``(eps_in, eps_out)`` is kept fixed until :meth:`reset_noise` is called,
    so every forward pass between two resets uses the same perturbed weights.
    The noise vectors are buffers: they are saved with the ``state_dict``.

    :param in_features: Size of each input sample
    :param out_features: Size of each output sample
    :param sigma_0: Initial noise scale; ``sigma`` is initialised to ``sigma_0 / sqrt(in_features)``
    """

    def __init__(self, in_features: int, out_features: int, sigma_0: float = 0.5):
        super().__init__()
        self.in_features = in_features
        self.out_features = out_features
        self.sigma_0 = sigma_0
        bound = 1.0 / math.sqrt(in_features)
        self.weight_mu = nn.Parameter(th.empty(out_features, in_features).uniform_(-bound, bound))
        self.bias_mu = nn.Parameter(th.empty(out_features).uniform_(-bound, bound))
        self.weight_sigma = nn.Parameter(th.full((out_features, in_features), sigma_0 * bound))
        self.bias_sigma = nn.Parameter(th.full((out_features,), sigma_0 * bound))
        self.register_buffer("eps_in", th.zeros(in_features))
        self.register_buffer("eps_out", th.zeros(out_features))
        self.reset_noise()

    def reset_noise(self) -> None:
        """Draw a new factorised noise sample ``(eps_in, eps_out)``."""
        self.eps_in.copy_(scaled_noise(self.in_features, self.eps_in.device))
        self.eps_out.copy_(scaled_noise(self.out_features, self.eps_out.device))

    def forward(self, x: th.Tensor, noise: bool = True) -> th.Tensor:
        """
        :param x: Input of shape ``(..., in_features)``
        :param noise: Whether to perturb the parameters with the current noise sample;
            if ``False`` only the mean parameters ``(mu_w, mu_b)`` are used
        :return: Output of shape ``(..., out_features)``
        """
        mean_output = F.linear(x, self.weight_mu, self.bias_mu)
        if not noise:
            return mean_output
        # (sigma_w * eps_out eps_in^T) x == (sigma_w (eps_in * x)) * eps_out, without forming the outer product
        noise_output = F.linear(x * self.eps_in, self.weight_sigma) * self.eps_out + self.bias_sigma * self.eps_out
        return mean_output + noise_output

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, sigma_0={self.sigma_0}"


class NoisyMLP(nn.Module):
    """
    Fully-connected network ``in_dim -> hidden... -> out_dim`` (activation between layers, none after the last)
    made of :class:`NoisyLinear` layers, or of plain ``nn.Linear`` layers when ``noisy=False``.

    :param in_dim: Input dimension
    :param hidden_dims: Sizes of the hidden layers
    :param out_dim: Output dimension
    :param activation_fn: Activation function between layers
    :param noisy: Whether the layers are noisy
    :param sigma_0: Initial noise scale of the noisy layers
    """

    def __init__(
        self,
        in_dim: int,
        hidden_dims: list[int],
        out_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        noisy: bool = True,
        sigma_0: float = 0.5,
    ):
        super().__init__()
        self.noisy = noisy
        dims = [in_dim, *hidden_dims, out_dim]
        self.layers = nn.ModuleList(
            NoisyLinear(d_in, d_out, sigma_0) if noisy else nn.Linear(d_in, d_out)
            for d_in, d_out in zip(dims[:-1], dims[1:])
        )
        self.activation = activation_fn()

    def reset_noise(self) -> None:
        """Draw a new noise sample in every noisy layer (no-op when ``noisy=False``)."""
        if self.noisy:
            for layer in self.layers:
                layer.reset_noise()

    def forward(self, x: th.Tensor, noise: bool = True) -> th.Tensor:
        """
        :param x: Input of shape ``(..., in_dim)``
        :param noise: Whether noisy layers use their noise sample (ignored when ``noisy=False``)
        :return: Output of shape ``(..., out_dim)``
        """
        for i, layer in enumerate(self.layers):
            x = layer(x, noise) if self.noisy else layer(x)
            if i < len(self.layers) - 1:
                x = self.activation(x)
        return x
