"""Context-conditioned MD3QN: the dueling head of eq. 7 on the features of ``s`` and a task variable ``z``, and the
encoder that infers ``z`` from a task's transitions: PEARL's ``q(z | c)`` (Rakelly et al. 2019) or MQL's recurrent
history context (Fakoor et al. 2020), each with MD3QN as the RL part.
"""

from __future__ import annotations

from typing import Any

import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, ReplayBufferSamples, Schedule
from torch import nn

from sb3_metashape.context.mql import HistoryEncoder
from sb3_metashape.context.pearl import ContextEncoder
from sb3_metashape.common.modules import AppendFixedContext
from sb3_metashape.meta_dqn.policies import MD3QNetwork, MD3QNPolicy, NatureCNNByDefault

__all__ = ["CnnPolicy", "ContextMD3QNetwork", "ContextMD3QNPolicy", "HistoryCnnPolicy",
           "HistoryMD3QNPolicy", "HistoryMlpPolicy", "MlpPolicy", "TaskConditionedMD3QNPolicy"]


class ContextMD3QNetwork(MD3QNetwork):
    """:class:`~sb3_metashape.meta_dqn.policies.MD3QNetwork` whose trunk reads ``[features(s), z]``.

    ``z`` is given per row (training) or, when it is not, taken from :attr:`task_variable`: what the algorithm sets
    for acting (one row per env of a VecEnv, or one row for all).

    :param latent_dim: size of ``z``
    :param kwargs: the arguments of ``MD3QNetwork``; ``features_dim`` is the features extractor's
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Discrete,
                 features_extractor: BaseFeaturesExtractor, features_dim: int, latent_dim: int = 5,
                 **kwargs: Any) -> None:
        super().__init__(observation_space, action_space, features_extractor, features_dim + latent_dim, **kwargs)
        self.features_dim = features_dim
        self.latent_dim = latent_dim
        #: ``z`` of the rows of the next forward passes that get none, shape ``(n_envs or 1, latent_dim)``
        self.task_variable: th.Tensor | None = None

    def latent(self, obs: PyTorchObs, z: th.Tensor | None = None) -> th.Tensor:
        """The trunk's output on ``[features(s), z]`` (``z``: rows, or :attr:`task_variable` when ``None``)."""
        features = self.extract_features(obs, self.features_extractor)
        if z is None:
            if self.task_variable is None:
                raise RuntimeError("no task variable z: pass z, or set task_variable (the algorithm infers it from "
                                   "the task's transitions)")
            z = self.task_variable
        if len(z) not in (1, len(features)):
            raise ValueError(f"{len(z)} rows of z for {len(features)} observations: give one z, or one per row")
        return self.trunk(th.cat([features, z.to(features.dtype).expand(len(features), -1)], dim=-1))

    def value_and_advantage(self, obs: PyTorchObs, z: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor]:
        """``(V(s, z), A(s, z, .))``."""
        return self.heads(self.latent(obs, z))

    def value(self, obs: PyTorchObs, z: th.Tensor | None = None) -> th.Tensor:
        return self.value_and_advantage(obs, z)[0]

    def forward(self, obs: PyTorchObs, z: th.Tensor | None = None) -> th.Tensor:
        """Q-values ``(n, n_actions)`` given ``z`` (rows of ``z``, or :attr:`task_variable`)."""
        return self.q_values(self.latent(obs, z))

    def _prior_inputs(self) -> list[nn.Module]:
        """``z = 0`` appended to the features: the prior's value is ``V(s, 0)``, at the mean of PEARL's ``N(0, I)``,
        what a context-free shaping prior can use."""
        return [AppendFixedContext(th.zeros(self.latent_dim, device=next(self.parameters()).device))]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(latent_dim=self.latent_dim)
        return data


class TaskConditionedMD3QNPolicy(MD3QNPolicy):
    """:class:`~sb3_metashape.meta_dqn.policies.MD3QNPolicy` with :class:`ContextMD3QNetwork` Q-networks and an
    encoder of a task's transitions (:meth:`make_encoder`), trained by the same optimizer; the base of PEARL's
    (:class:`ContextMD3QNPolicy`) and MQL's (:class:`HistoryMD3QNPolicy`) policies.

    The encoder reads a transition as ``[features(s), one_hot(a), r, features(s')]``, with the online network's
    features extractor (the raw observation for MLPs, the CNN's features for images), ``r`` the n-step return of the
    replay buffer's sample.

    :param latent_dim: size of ``z``
    :param encoder_net_arch: hidden layers of the encoder
    :param kwargs: the arguments of ``MD3QNPolicy``
    """

    q_net: ContextMD3QNetwork
    q_net_target: ContextMD3QNetwork

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Discrete, lr_schedule: Schedule,
                 *args: Any, latent_dim: int = 5, encoder_net_arch: tuple[int, ...] = (64, 64),
                 **kwargs: Any) -> None:
        if latent_dim < 1:
            raise ValueError(f"latent_dim must be >= 1, got {latent_dim}")
        self.latent_dim = latent_dim
        self.encoder_net_arch = tuple(encoder_net_arch)
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)

    def make_q_net(self) -> ContextMD3QNetwork:
        net_args = self._update_features_extractor(self.net_args, features_extractor=None)
        return ContextMD3QNetwork(**net_args, dueling=self.dueling, latent_dim=self.latent_dim).to(self.device)

    def make_encoder(self, transition_dim: int) -> nn.Module:
        """The encoder of rows of ``transition_dim`` numbers."""
        raise NotImplementedError

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        transition_dim = 2 * self.q_net.features_dim + int(self.action_space.n) + 1
        self.encoder = self.make_encoder(transition_dim).to(self.device)
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            [*self.q_net.parameters(), *self.encoder.parameters()], lr=lr_schedule(1), **self.optimizer_kwargs)

    def context_transitions(self, samples: ReplayBufferSamples) -> th.Tensor:
        """The encoder's input rows ``[features(s), one_hot(a), r, features(s')]`` of ``samples``."""
        features = lambda obs: self.q_net.extract_features(obs, self.q_net.features_extractor)  # noqa: E731
        actions = F.one_hot(samples.actions.flatten().long(), int(self.action_space.n)).float()
        return th.cat([features(samples.observations), actions, samples.rewards.reshape(-1, 1).float(),
                       features(samples.next_observations)], dim=-1)

    def _encode(self, samples: ReplayBufferSamples, n_tasks: int) -> Any:
        """The encoder on ``n_tasks`` consecutive equal row blocks of ``samples``, one block per task."""
        rows = self.context_transitions(samples)
        return self.encoder(rows.view(n_tasks, -1, rows.shape[-1]))

    def set_task_variable(self, z: th.Tensor | None) -> None:
        """The ``z`` of the forward passes that get none (acting; Algorithm 2's updates), in the online and the
        target network: rows per env, or one row."""
        z = None if z is None else z.detach().to(self.device)
        self.q_net.task_variable = self.q_net_target.task_variable = z

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(latent_dim=self.latent_dim, encoder_net_arch=self.encoder_net_arch)
        return data


class ContextMD3QNPolicy(TaskConditionedMD3QNPolicy):
    """PEARL's policy: :class:`TaskConditionedMD3QNPolicy` whose encoder is PEARL's ``q(z | c)``, a product of
    Gaussian factors over the context's transitions (latent_dim 5 by default, as PEARL's)."""

    def make_encoder(self, transition_dim: int) -> nn.Module:
        return ContextEncoder(transition_dim, self.latent_dim, self.encoder_net_arch)

    def posterior(self, samples: ReplayBufferSamples, n_tasks: int) -> tuple[th.Tensor, th.Tensor]:
        """``q(z | c)`` of each of ``n_tasks`` tasks whose contexts are the consecutive equal row blocks of
        ``samples``: ``(mean, variance)``, each ``(n_tasks, latent_dim)``."""
        return self._encode(samples, n_tasks)


class HistoryMD3QNPolicy(TaskConditionedMD3QNPolicy):
    """MQL's policy: :class:`TaskConditionedMD3QNPolicy` whose encoder is a GRU over a task's recent transitions in
    the order they happened (:class:`~sb3_metashape.context.mql.HistoryEncoder`), a deterministic ``z``."""

    def make_encoder(self, transition_dim: int) -> nn.Module:
        return HistoryEncoder(transition_dim, self.latent_dim, self.encoder_net_arch[-1])

    def history_context(self, samples: ReplayBufferSamples, n_tasks: int) -> th.Tensor:
        """``z`` of each of ``n_tasks`` tasks whose histories (oldest first) are the consecutive equal row blocks
        of ``samples``, shape ``(n_tasks, latent_dim)``."""
        return self._encode(samples, n_tasks)

    def empty_history_context(self, n_tasks: int = 1) -> th.Tensor:
        """``z`` of a task with no transitions yet: the GRU over one row of zeros, ``(n_tasks, latent_dim)``."""
        return self.encoder(th.zeros(n_tasks, 1, self.encoder.gru.input_size, device=self.device))


MlpPolicy = ContextMD3QNPolicy
HistoryMlpPolicy = HistoryMD3QNPolicy


class CnnPolicy(NatureCNNByDefault, ContextMD3QNPolicy):
    """:class:`ContextMD3QNPolicy` with SB3's NatureCNN by default."""


class HistoryCnnPolicy(NatureCNNByDefault, HistoryMD3QNPolicy):
    """:class:`HistoryMD3QNPolicy` with SB3's NatureCNN by default."""
