"""``LIRPGMeta``: the LIRPG-META baseline (Zheng et al. 2020, "What Can Learned Intrinsic Rewards Capture?"): an
intrinsic reward meta-learned so that a fresh policy-gradient agent learning from it gets high extrinsic return."""

from __future__ import annotations

from functools import partial
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from torch.func import functional_call

from sb3_metashape.lirpg.wrappers import IntrinsicReward
from sb3_metashape.policy_maml.maml_rl import PGBatch
from sb3_metashape.policy_maml.policies import TransitionMLP
from sb3_metashape.policy_maml.policy_maml import PolicyMAML
from sb3_metashape.tasks.base import Task

__all__ = ["LIRPGMeta", "discounted_returns"]

REWARD = "reward."  # prefix of the intrinsic reward's parameters among the meta-parameters


def discounted_returns(rewards: th.Tensor, episode_starts: th.Tensor, gamma: float) -> th.Tensor:
    """``G_t = sum_{t' >= t in t's episode} gamma^(t' - t) r_t'`` of one rollout (cut at its end), as one matrix
    product so that it stays differentiable in ``rewards``.

    :param rewards: ``(T,)``
    :param episode_starts: ``(T,)``, 1 where a step starts an episode
    :param gamma: discount
    """
    steps = th.arange(rewards.shape[-1], device=rewards.device)
    episode = th.cumsum(episode_starts, dim=-1)
    later = steps[None, :] - steps[:, None]  # t' - t
    weights = th.where((later >= 0) & (episode[:, None] == episode[None, :]),
                       gamma ** later.clamp(min=0).to(rewards.dtype), th.zeros((), dtype=rewards.dtype))
    return weights @ rewards


class LIRPGMeta(PolicyMAML):
    """LIRPG-META: an intrinsic reward ``r_eta(s, a, s')`` meta-learned across tasks so that a fresh agent that
    learns from it, and from nothing else, gets high extrinsic return.

    Each iteration is one lifetime of a fresh agent per task: the actor is re-initialised, samples the pre-update
    trajectories, takes one policy-gradient step on the intrinsic returns (discounted sums of ``r_eta`` within each
    episode, normalised per task), and samples the post-update trajectories. The TRPO steps of
    :class:`~sb3_metashape.policy_maml.PolicyMAML` then move ``eta`` only, on the post-update surrogate of the
    extrinsic advantages, through the inner step. Zheng et al. learn over lifetimes of many updates with a recurrent
    reward; here a lifetime is one update and the reward sees a transition. At meta-test :meth:`intrinsic_reward`
    replaces the task's reward for a fresh stock agent (:class:`~sb3_metashape.lirpg.IntrinsicRewardWrapper`).

    .. code-block:: python

        from stable_baselines3 import DQN
        from sb3_metashape.lirpg import IntrinsicRewardWrapper, LIRPGMeta
        from sb3_metashape.tasks import CartPoles

        train, test = CartPoles().split(50, 5, seed=0)
        meta = LIRPGMeta("MlpPolicy", train, seed=0).learn(20_000)
        env = IntrinsicRewardWrapper(test[0].make_env(), meta.intrinsic_reward())
        DQN("MlpPolicy", env).learn(20_000)

    :param reward_net_arch: hidden layer sizes of ``r_eta`` (a :class:`~sb3_metashape.policy_maml.TransitionMLP`)
    :param kwargs: the arguments of :class:`~sb3_metashape.policy_maml.PolicyMAML` (``first_order`` would cut
        ``eta``'s only path to the objective, so it is refused)
    """

    learned_module: ClassVar[str | None] = "reward_net"

    def __init__(self, policy: Any, task_sampler: Any = None, reward_net_arch: tuple[int, ...] = (64, 64),
                 **kwargs: Any) -> None:
        self.reward_net_arch = tuple(reward_net_arch)
        super().__init__(policy, task_sampler, **kwargs)

    def _setup_model(self) -> None:  # on construction and on ``load``
        super()._setup_model()
        self.reward_net = TransitionMLP(self.observation_space, int(self.action_space.n), self.reward_net_arch,
                                        self.policy.normalize_images).to(self.device)

    def _iteration(self, tasks: list[Task], callback: BaseCallback) -> bool:
        """A new lifetime: a fresh actor (SB3's initialisation), then :meth:`PolicyMAML._iteration`."""
        policy = self.policy
        for module, gain in ((policy.pi_features_extractor, np.sqrt(2)), (policy.mlp_extractor.policy_net, np.sqrt(2)),
                             (policy.action_net, 0.01)):
            module.apply(partial(policy.init_weights, gain=gain))
        return super()._iteration(tasks, callback)

    def _inner_inputs(self, buffer: RolloutBuffer, next_observations: th.Tensor) -> tuple[th.Tensor, ...]:
        return next_observations, self._by_task(buffer.episode_starts)

    def inner_advantages(self, params: dict[str, th.Tensor], batch: PGBatch, *inputs: th.Tensor) -> th.Tensor:
        """The normalised intrinsic returns of one task's batch, ``eta`` read from ``params``."""
        next_observations, episode_starts = inputs
        eta = {name[len(REWARD):]: p for name, p in params.items() if name.startswith(REWARD)}
        rewards = functional_call(self.reward_net, eta, (batch.observations, batch.actions, next_observations))
        returns = discounted_returns(rewards, episode_starts.to(rewards.dtype), self.gamma)
        return (returns - returns.mean()) / (returns.std() + 1e-8)

    def _meta_parameters(self) -> dict[str, th.nn.Parameter]:
        """The intrinsic reward's parameters (prefixed ``reward.``); the agent is not meta-learned."""
        return {REWARD + name: p for name, p in self.reward_net.named_parameters()}

    def intrinsic_reward(self) -> IntrinsicReward:
        """``r_eta`` as a function of one transition of a task's env (raw observations)."""
        raw_space = self.task_sampler.observation_space if self.task_sampler is not None else self.observation_space
        return IntrinsicReward(self.reward_net, raw_space,
                               transpose_images=raw_space.shape != self.observation_space.shape)
