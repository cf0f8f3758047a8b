"""MD3QN networks: the dueling max-form head of the paper's eq. 7 (and the non-dueling MDDQN variant).

``Q(s, a) = V(s) + A(s, a) - max_a' A(s, a')`` so that ``max_a Q(s, a) = V(s)``: the V head learns ``V*`` directly
and becomes the shaping potential (:meth:`MD3QNetwork.prior_modules`).
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, NatureCNN, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.dqn.policies import DQNPolicy, QNetwork
from torch import nn

from sb3_metashape.common.modules import MaxOverActions, SqueezeLast
from sb3_metashape.common.policies import OnlineNetworkTrainingMode

__all__ = ["MD3QNetwork", "MD3QNPolicy", "MlpPolicy", "CnnPolicy", "dueling_q"]


def dueling_q(value: th.Tensor, advantage: th.Tensor) -> th.Tensor:
    """Eq. 7: ``Q(s, a) = V(s) + A(s, a) - max_a' A(s, a')`` (max, not mean, so ``max_a Q = V``).

    :param value: ``V(s)``, shape ``(n,)``
    :param advantage: ``A(s, .)``, shape ``(n, n_actions)``
    """
    return value.unsqueeze(-1) + (advantage - advantage.max(dim=-1, keepdim=True).values)


class MD3QNetwork(QNetwork):
    """Q-network with a shared trunk and either a dueling ``V``/``A`` head (eq. 7) or a plain Q head (MDDQN).

    :param observation_space: observation space
    :param action_space: discrete action space
    :param features_extractor: features extractor
    :param features_dim: number of features
    :param net_arch: hidden layers of the shared trunk between features and heads
    :param activation_fn: activation function
    :param normalize_images: divide images by 255
    :param dueling: eq. 7 dueling head (MD3QN) if True; plain Q head with ``V = max_a Q``, ``A = Q - V`` (MDDQN) if False
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        dueling: bool = True,
    ) -> None:
        super().__init__(observation_space, action_space, features_extractor, features_dim, net_arch or [],
                         activation_fn, normalize_images)
        del self.q_net  # replaced by trunk + heads
        self.dueling = dueling
        self.trunk = nn.Sequential(*create_mlp(features_dim, -1, self.net_arch, activation_fn))
        latent_dim = self.net_arch[-1] if self.net_arch else features_dim
        n_actions = int(action_space.n)
        if dueling:
            self.value_head = nn.Linear(latent_dim, 1)
            self.advantage_head = nn.Linear(latent_dim, n_actions)
        else:
            self.q_head = nn.Linear(latent_dim, n_actions)

    def latent(self, obs: PyTorchObs) -> th.Tensor:
        """The trunk's output, what the heads read."""
        return self.trunk(self.extract_features(obs, self.features_extractor))

    def heads(self, latent: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``(V, A)`` of the trunk's output, shapes ``(n,)`` and ``(n, n_actions)``; for MDDQN ``V = max_a Q``,
        ``A = Q - V``."""
        if self.dueling:
            return self.value_head(latent).squeeze(-1), self.advantage_head(latent)
        q_values = self.q_head(latent)
        value = q_values.max(dim=-1).values
        return value, q_values - value.unsqueeze(-1)

    def q_values(self, latent: th.Tensor) -> th.Tensor:
        """Q-values of the trunk's output (eq. 7's ``V + A - max_a A``, or MDDQN's Q head)."""
        return dueling_q(*self.heads(latent)) if self.dueling else self.q_head(latent)

    def value_and_advantage(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """``(V(s), A(s, .))`` of shapes ``(n,)`` and ``(n, n_actions)``."""
        return self.heads(self.latent(obs))

    def value(self, obs: PyTorchObs) -> th.Tensor:
        """The potential ``V(s)``, shape ``(n,)``."""
        return self.value_and_advantage(obs)[0]

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        """Q-values, shape ``(n, n_actions)``."""
        return self.q_values(self.latent(obs))

    def prior_modules(self) -> tuple[nn.Module, nn.Module]:
        """``(features_extractor, value_head)`` modules computing ``V(s)`` (copies), for :class:`~sb3_metashape.Prior`."""
        import copy

        head = self.value_head if self.dueling else self.q_head
        tail: nn.Module = SqueezeLast() if self.dueling else MaxOverActions()
        value_net = nn.Sequential(*self._prior_inputs(), copy.deepcopy(self.trunk), copy.deepcopy(head), tail)
        return copy.deepcopy(self.features_extractor), value_net

    def _prior_inputs(self) -> list[nn.Module]:
        """Modules between the features and the trunk in the prior's value net (none here)."""
        return []

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(dueling=self.dueling)
        return data


class MD3QNPolicy(OnlineNetworkTrainingMode, DQNPolicy):
    """DQN policy whose Q-network is an :class:`MD3QNetwork` (online and target), as SB3's ``DQNPolicy``.

    :param net_arch: trunk hidden layers; default ``[32, 32]`` for flat observations (the paper's CartPole net) and
        ``[]`` behind a CNN features extractor
    :param dueling: eq. 7 dueling head (True, MD3QN) or plain Q head (False, MDDQN)
    :param kwargs: the other arguments of SB3's ``DQNPolicy``
    """

    q_net: MD3QNetwork
    q_net_target: MD3QNetwork

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        dueling: bool = True,
    ) -> None:
        self.dueling = dueling
        if net_arch is None:
            net_arch = [32, 32] if features_extractor_class is FlattenExtractor else []
        super().__init__(observation_space, action_space, lr_schedule, net_arch, activation_fn,
                         features_extractor_class, features_extractor_kwargs, normalize_images, optimizer_class,
                         optimizer_kwargs)

    def make_q_net(self) -> MD3QNetwork:
        net_args = self._update_features_extractor(self.net_args, features_extractor=None)
        return MD3QNetwork(**net_args, dueling=self.dueling).to(self.device)

    def value(self, obs: PyTorchObs) -> th.Tensor:
        """The potential ``V(s)`` of the online network, shape ``(n,)``."""
        return self.q_net.value(obs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(dueling=self.dueling)
        return data


MlpPolicy = MD3QNPolicy


class NatureCNNByDefault:
    """A policy mixin: SB3's NatureCNN (64x64 pixels) is the default features extractor; task samplers may pass
    another (GridMazes: ``MazeCNN``) through their ``policy_kwargs``."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN,
                 **kwargs: Any) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)  # type: ignore[call-arg]


class CnnPolicy(NatureCNNByDefault, MD3QNPolicy):
    """:class:`MD3QNPolicy` with SB3's NatureCNN by default."""
