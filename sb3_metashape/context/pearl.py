"""PEARL's probabilistic context (Rakelly et al. 2019): a Gaussian factor per transition, their product as the
posterior over the task variable ``z``, and its KL to the unit Gaussian prior."""

from __future__ import annotations

import torch as th
import torch.nn.functional as F
from torch import nn

__all__ = ["ContextEncoder", "product_of_gaussians", "kl_to_standard_normal"]

#: the smallest variance a factor may have (a factor of variance 0 would pin the product to its mean)
MIN_VARIANCE = 1e-7


def product_of_gaussians(means: th.Tensor, variances: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """The (normalised) product of diagonal Gaussian factors along the second-to-last dim: precision the sum of the
    factors' precisions, mean their precision-weighted mean.

    :param means: ``(..., N, latent)``, one factor per transition
    :param variances: same shape, positive
    :return: ``(mean, variance)`` of shape ``(..., latent)``
    """
    precisions = 1.0 / variances.clamp(min=MIN_VARIANCE)
    variance = 1.0 / precisions.sum(dim=-2)
    return variance * (precisions * means).sum(dim=-2), variance


def kl_to_standard_normal(mean: th.Tensor, variance: th.Tensor) -> th.Tensor:
    """``KL(N(mean, diag variance) || N(0, I))``, summed over the latent dim."""
    return 0.5 * (variance + mean.square() - 1.0 - variance.log()).sum(dim=-1)


class ContextEncoder(nn.Module):
    """``q(z | c)``: an MLP maps each transition ``(s, a, r, s')`` of the context to a Gaussian factor; the posterior
    is their product (:func:`product_of_gaussians`).

    :param transition_dim: size of a flattened transition
    :param latent_dim: size of ``z``
    :param net_arch: hidden layer sizes
    """

    def __init__(self, transition_dim: int, latent_dim: int, net_arch: tuple[int, ...] = (64, 64)) -> None:
        super().__init__()
        sizes = [transition_dim, *net_arch]
        layers: list[nn.Module] = []
        for n_in, n_out in zip(sizes, sizes[1:]):
            layers += [nn.Linear(n_in, n_out), nn.ReLU()]
        self.net = nn.Sequential(*layers, nn.Linear(sizes[-1], 2 * latent_dim))
        self.latent_dim = latent_dim

    def factors(self, transitions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Each transition's factor: ``(means, variances)``, ``(..., N, latent)``."""
        means, raw = self.net(transitions).split(self.latent_dim, dim=-1)
        return means, F.softplus(raw)

    def forward(self, transitions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The posterior ``(mean, variance)`` of ``z`` given the context ``transitions`` ``(..., N, dim)``."""
        return product_of_gaussians(*self.factors(transitions))
