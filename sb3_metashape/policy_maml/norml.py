"""``NoRML``: the NORML baseline (Yang et al. 2019, "NoRML: No-Reward Meta Learning"): POLICY-BASED MAML whose inner
step reads a learned advantage instead of the task's rewards."""

from __future__ import annotations

from typing import Any

import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.preprocessing import preprocess_obs
from torch import nn
from torch.func import functional_call

from sb3_metashape.policy_maml.maml_rl import MetaObjective, PGBatch
from sb3_metashape.policy_maml.policy_maml import PolicyMAML

__all__ = ["LearnedAdvantage", "NoRML"]

ADVANTAGE = "advantage."  # prefix of the learned advantage's parameters among the meta-parameters


class LearnedAdvantage(nn.Module):
    """NORML's advantage ``A_psi(s, a, s')``: an MLP on the flattened (preprocessed) ``s`` and ``s'`` and a one-hot
    ``a``. Seeing ``s'`` lets it tell tasks apart by their dynamics without rewards.

    :param observation_space: the (algorithm's) observation space
    :param n_actions: number of discrete actions
    :param net_arch: hidden layer sizes
    :param normalize_images: scale image observations to [0, 1] first, as the policy does
    """

    def __init__(self, observation_space: spaces.Space, n_actions: int, net_arch: tuple[int, ...] = (64, 64),
                 normalize_images: bool = True) -> None:
        super().__init__()
        self.observation_space, self.n_actions, self.normalize_images = observation_space, n_actions, normalize_images
        sizes = [2 * spaces.flatdim(observation_space) + n_actions, *net_arch]
        layers: list[nn.Module] = []
        for n_in, n_out in zip(sizes, sizes[1:]):
            layers += [nn.Linear(n_in, n_out), nn.Tanh()]
        self.net = nn.Sequential(*layers, nn.Linear(sizes[-1], 1))

    def _flat(self, observations: th.Tensor) -> th.Tensor:
        flat = preprocess_obs(observations, self.observation_space, normalize_images=self.normalize_images)
        return flat.reshape(*observations.shape[: observations.dim() - len(self.observation_space.shape)], -1)

    def forward(self, observations: th.Tensor, actions: th.Tensor, next_observations: th.Tensor) -> th.Tensor:
        inputs = [self._flat(observations), F.one_hot(actions.long(), self.n_actions).float(),
                  self._flat(next_observations)]
        return self.net(th.cat(inputs, dim=-1)).squeeze(-1)


class NoRML(PolicyMAML):
    """NORML: :class:`~sb3_metashape.policy_maml.PolicyMAML` whose inner step
    ``phi_i = theta - alpha grad_theta (-mean_t log pi(a_t|s_t) A_psi(s_t, a_t, s_t+1))`` uses a learned advantage
    and no rewards; ``psi`` is meta-learned with theta by the same TRPO steps on the post-update surrogate (whose
    advantages come from the task's rewards). Meta-testing then adapts without rewards
    (:class:`~sb3_metashape.meta_test.PolicyGradient` with ``learned_advantage``). The paper's learned offset of the
    inner step is left out.

    .. code-block:: python

        from sb3_metashape.policy_maml import NoRML
        from sb3_metashape.tasks import CartPoles

        train, test = CartPoles().split(50, 5, seed=0)
        model = NoRML("MlpPolicy", train, seed=0).learn(20_000)

    :param advantage_net_arch: hidden layer sizes of ``A_psi``
    :param kwargs: the arguments of :class:`~sb3_metashape.policy_maml.PolicyMAML`
    """

    def __init__(self, policy: Any, task_sampler: Any = None, advantage_net_arch: tuple[int, ...] = (64, 64),
                 **kwargs: Any) -> None:
        self.advantage_net_arch = tuple(advantage_net_arch)
        super().__init__(policy, task_sampler, **kwargs)

    def _setup_model(self) -> None:  # on construction and on ``load``
        super()._setup_model()
        self.advantage_net = LearnedAdvantage(self.observation_space, int(self.action_space.n),
                                              self.advantage_net_arch, self.policy.normalize_images).to(self.device)

    def learned_advantages(self, params: dict[str, th.Tensor], batch: PGBatch,
                           next_observations: th.Tensor) -> th.Tensor:
        """``A_psi(s, a, s')`` on ``batch`` with ``psi`` read from ``params`` (the meta-parameters)."""
        psi = {name[len(ADVANTAGE):]: p for name, p in params.items() if name.startswith(ADVANTAGE)}
        return functional_call(self.advantage_net, psi, (batch.observations, batch.actions, next_observations))

    def _inner_batches(self, buffer: RolloutBuffer, next_observations: th.Tensor) -> PGBatch:
        """The pre-update trajectories with ``A_psi`` in place of their rewards' advantages."""
        batch = self._task_batches(buffer)
        with th.no_grad():
            return batch._replace(advantages=self.advantage_net(batch.observations, batch.actions, next_observations))

    def _objective(self, inner: PGBatch, outer: PGBatch, pre_next_observations: th.Tensor) -> MetaObjective:
        return MetaObjective(self.actor, inner, outer, self.inner_learning_rate, self.first_order,
                             inner_advantages=self.learned_advantages, pre_next_observations=pre_next_observations)

    def _meta_parameters(self) -> dict[str, th.nn.Parameter]:
        """The actor's parameters and the learned advantage's (prefixed ``advantage.``)."""
        return {**super()._meta_parameters(),
                **{ADVANTAGE + name: p for name, p in self.advantage_net.named_parameters()}}

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        return [*state_dicts, "advantage_net"], tensors

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "advantage_net"]
