"""Rainbow networks: categorical (C51) return distribution with a dueling, noisy head."""

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, NatureCNN, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_metashape.common.policies import OnlineNetworkTrainingMode
from sb3_metashape.rainbow.noisy import NoisyMLP


class RainbowNetwork(BasePolicy):
    """
    Distributional dueling network: for every action ``a`` a categorical distribution over the fixed
    support ``z_i = v_min + i (v_max - v_min) / (n_atoms - 1)``, ``i = 0..n_atoms-1``.

    ``features -> trunk (net_arch, plain layers) -> value head V (n_atoms) and advantage head A (n_actions x n_atoms)``
    (both heads ``head_arch``, noisy layers when ``noisy``); the logits are the dueling combination
    ``V(s) + A(s, a) - mean_a' A(s, a')``, and the probabilities their softmax over atoms.

    :param observation_space: Observation space
    :param action_space: Action space
    :param features_extractor: Network to extract features
    :param features_dim: Number of features
    :param n_atoms: Number of atoms of the support
    :param v_min: Smallest atom of the support
    :param v_max: Largest atom of the support
    :param net_arch: Hidden layer sizes of the shared trunk (plain linear layers)
    :param head_arch: Hidden layer sizes of each of the value and advantage heads
    :param activation_fn: Activation function
    :param noisy: Whether the heads use factorised Gaussian noisy layers
    :param sigma_0: Initial noise scale of the noisy layers
    :param normalize_images: Whether to normalize images or not, dividing by 255.0 (True by default)
    """

    action_space: spaces.Discrete
    support: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        n_atoms: int = 51,
        v_min: float = -10.0,
        v_max: float = 10.0,
        net_arch: list[int] | None = None,
        head_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        noisy: bool = True,
        sigma_0: float = 0.5,
        normalize_images: bool = True,
    ):
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
        )
        assert n_atoms >= 2 and v_max > v_min, f"Invalid support: n_atoms={n_atoms}, [v_min, v_max]=[{v_min}, {v_max}]"
        self.features_dim = features_dim
        self.n_atoms = n_atoms
        self.v_min = v_min
        self.v_max = v_max
        self.net_arch = [] if net_arch is None else net_arch
        self.head_arch = [] if head_arch is None else head_arch
        self.activation_fn = activation_fn
        self.noisy = noisy
        self.sigma_0 = sigma_0
        self.n_actions = int(self.action_space.n)
        self.register_buffer("support", th.linspace(v_min, v_max, n_atoms), persistent=False)

        self.trunk = nn.Sequential(*create_mlp(features_dim, 0, self.net_arch, activation_fn))
        trunk_dim = self.net_arch[-1] if self.net_arch else features_dim
        self.value_head = NoisyMLP(trunk_dim, self.head_arch, n_atoms, activation_fn, noisy, sigma_0)
        self.advantage_head = NoisyMLP(
            trunk_dim, self.head_arch, self.n_actions * n_atoms, activation_fn, noisy, sigma_0
        )

    def reset_noise(self) -> None:
        """Draw a new noise sample for both heads."""
        self.value_head.reset_noise()
        self.advantage_head.reset_noise()

    def forward(self, obs: PyTorchObs, noise: bool = True) -> th.Tensor:
        """
        Log-probabilities of the return distribution of every action.

        :param obs: Observation batch
        :param noise: Whether the noisy layers use their current noise sample (``False``: mean weights)
        :return: Log-probabilities, shape ``(batch, n_actions, n_atoms)``
        """
        latent = self.trunk(self.extract_features(obs, self.features_extractor))
        value = self.value_head(latent, noise).view(-1, 1, self.n_atoms)
        advantage = self.advantage_head(latent, noise).view(-1, self.n_actions, self.n_atoms)
        logits = value + advantage - advantage.mean(dim=1, keepdim=True)
        return th.log_softmax(logits, dim=2)

    def q_values(self, obs: PyTorchObs, noise: bool = True) -> th.Tensor:
        """
        Expected returns ``Q(s, a) = sum_i z_i p_i(s, a)``.

        :param obs: Observation batch
        :param noise: Whether the noisy layers use their current noise sample
        :return: Q-values, shape ``(batch, n_actions)``
        """
        return (self(obs, noise).exp() * self.support).sum(dim=2)

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        # Deterministic: greedy w.r.t. the mean network; otherwise greedy w.r.t. the current noisy network
        return self.q_values(observation, noise=not deterministic).argmax(dim=1).reshape(-1)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                features_dim=self.features_dim,
                n_atoms=self.n_atoms,
                v_min=self.v_min,
                v_max=self.v_max,
                net_arch=self.net_arch,
                head_arch=self.head_arch,
                activation_fn=self.activation_fn,
                noisy=self.noisy,
                sigma_0=self.sigma_0,
                features_extractor=self.features_extractor,
            )
        )
        return data


class RainbowPolicy(OnlineNetworkTrainingMode, BasePolicy):
    """
    Policy class with online and target :class:`RainbowNetwork` for Rainbow.

    :param observation_space: Observation space
    :param action_space: Action space
    :param lr_schedule: Learning rate schedule (could be constant)
    :param n_atoms: Number of atoms of the categorical support
    :param v_min: Smallest atom of the support
    :param v_max: Largest atom of the support
    :param net_arch: Hidden layer sizes of the shared trunk (``[128]`` by default, ``[]`` with ``NatureCNN``)
    :param head_arch: Hidden layer sizes of each of the value and advantage heads
        (``[128]`` by default, ``[512]`` with ``NatureCNN``)
    :param activation_fn: Activation function
    :param noisy: Whether the heads use factorised Gaussian noisy layers
    :param sigma_0: Initial noise scale of the noisy layers
    :param features_extractor_class: Features extractor to use.
    :param features_extractor_kwargs: Keyword arguments to pass to the features extractor.
    :param normalize_images: Whether to normalize images or not, dividing by 255.0 (True by default)
    :param optimizer_class: The optimizer to use, ``th.optim.Adam`` by default
    :param optimizer_kwargs: Additional keyword arguments, excluding the learning rate, to pass to the optimizer
    """

    q_net: RainbowNetwork
    q_net_target: RainbowNetwork

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        n_atoms: int = 51,
        v_min: float = -10.0,
        v_max: float = 10.0,
        net_arch: list[int] | None = None,
        head_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        noisy: bool = True,
        sigma_0: float = 0.5,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
        )
        image_features = features_extractor_class == NatureCNN
        if net_arch is None:
            net_arch = [] if image_features else [128]
        if head_arch is None:
            head_arch = [512] if image_features else [128]

        self.net_args = {
            "observation_space": self.observation_space,
            "action_space": self.action_space,
            "n_atoms": n_atoms,
            "v_min": v_min,
            "v_max": v_max,
            "net_arch": net_arch,
            "head_arch": head_arch,
            "activation_fn": activation_fn,
            "noisy": noisy,
            "sigma_0": sigma_0,
            "normalize_images": normalize_images,
        }
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        """
        Create the networks and the optimizer.

        :param lr_schedule: Learning rate schedule, ``lr_schedule(1)`` is the initial learning rate
        """
        self.q_net = self.make_q_net()
        self.q_net_target = self.make_q_net()
        self.q_net_target.load_state_dict(self.q_net.state_dict())
        self.q_net_target.set_training_mode(False)

        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.q_net.parameters(),
            lr=lr_schedule(1),
            **self.optimizer_kwargs,
        )

    def make_q_net(self) -> RainbowNetwork:
        # Make sure we always have separate networks for features extractors etc
        net_args = self._update_features_extractor(self.net_args, features_extractor=None)
        return RainbowNetwork(**net_args).to(self.device)

    def reset_noise(self) -> None:
        """Draw a new noise sample for the online network (the one used to act)."""
        self.q_net.reset_noise()

    def value(self, obs: PyTorchObs) -> th.Tensor:
        """
        State value of the greedy action under the online mean (noise-free) network:
        ``V(s) = max_a E[Z(s, a)] = max_a sum_i z_i p_i(s, a)``. Used as the shaping potential.

        :param obs: Observation batch (as tensor, see :meth:`obs_to_tensor`)
        :return: Values, shape ``(batch,)``
        """
        return self.q_net.q_values(obs, noise=False).max(dim=1).values

    def forward(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self.q_net._predict(obs, deterministic=deterministic)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                n_atoms=self.net_args["n_atoms"],
                v_min=self.net_args["v_min"],
                v_max=self.net_args["v_max"],
                net_arch=self.net_args["net_arch"],
                head_arch=self.net_args["head_arch"],
                activation_fn=self.net_args["activation_fn"],
                noisy=self.net_args["noisy"],
                sigma_0=self.net_args["sigma_0"],
                lr_schedule=self._dummy_schedule,  # dummy lr schedule, not needed for loading policy alone
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                features_extractor_class=self.features_extractor_class,
                features_extractor_kwargs=self.features_extractor_kwargs,
            )
        )
        return data


MlpPolicy = RainbowPolicy


class CnnPolicy(RainbowPolicy):
    """:class:`RainbowPolicy` for images: ``NatureCNN`` features extractor by default (same parameters)."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN,
                 **kwargs: Any) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)
