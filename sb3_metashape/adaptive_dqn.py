"""Meta-testing from a meta-learned theta on one new task: Algorithm 2 (``AdaptiveShapingDQN``) and the VANILLA MAML
baseline (``VanillaMAMLDQN``, plain Q-learning from theta)."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples
from stable_baselines3.common.vec_env import VecTransposeImage
from stable_baselines3.dqn import DQN

from sb3_metashape.maml import double_dqn_targets, td_loss
from sb3_metashape.multitask_dqn import MultiTaskDQN
from sb3_metashape.policies import CnnPolicy, MD3QNPolicy, MlpPolicy
from sb3_metashape.prior import describe_space_mismatch

__all__ = ["MetaTestDQN", "AdaptiveShapingDQN", "VanillaMAMLDQN", "shaped_n_step_reward"]

SelfMetaTestDQN = TypeVar("SelfMetaTestDQN", bound="MetaTestDQN")


def shaped_n_step_reward(n_step_reward: th.Tensor, value: th.Tensor, next_value: th.Tensor, dones: th.Tensor,
                         discounts: th.Tensor) -> th.Tensor:
    """The n-step shaped return ``R'_n = R_n + gamma^m (1 - done) V(s_m) - V(s_0)``.

    Shaping telescopes over the window: ``sum_k gamma^k (r_k + gamma V(s_{k+1}) - V(s_k))`` leaves only the two
    ends, with ``V(s_m) = 0`` at a true termination (``m`` = the window's length, ``discounts = gamma^m``).
    """
    return n_step_reward + discounts * (1.0 - dones) * next_value - value


class MetaTestDQN(DQN):
    """Single-task DQN that starts from a meta-trained MD3QN (``phi_j <- theta``) with a fresh replay buffer.

    Build it with :meth:`from_meta`; then the usual SB3 surface (``learn``, ``predict``, ``save``/``load``).
    Subclasses define the update. Targets use a target network (``target_update_interval``, as SB3's DQN).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}
    policy: MD3QNPolicy

    def __init__(self, policy: str | type[MD3QNPolicy], env: GymEnv | str | None, learning_rate: float = 1e-3,
                 n_steps: int = 3, exploration_initial_eps: float = 0.1, **kwargs: Any) -> None:
        super().__init__(policy, env, learning_rate=learning_rate, n_steps=n_steps,
                         exploration_initial_eps=exploration_initial_eps, **kwargs)

    @classmethod
    def from_meta(cls: type[SelfMetaTestDQN], meta: MultiTaskDQN | str | Path, env: GymEnv | str,
                  **kwargs: Any) -> SelfMetaTestDQN:
        """Start from the parameters theta of a meta-trained model (or the path of its saved zip).

        :param meta: a :class:`~sb3_metashape.MetaDQN` (or another ``MultiTaskDQN``) or the path of its ``.zip``
        :param env: the new task's env; its spaces must be the meta-training ones (for another action space use
            shaping-only: ``PotentialShapingWrapper(env, meta.prior())``)
        :param kwargs: arguments of this class; ``gamma`` and ``n_steps`` default to the meta model's
        :raises ValueError: the env's spaces differ from the meta model's
        """
        if isinstance(meta, (str, Path)):
            from sb3_metashape.meta_dqn import MetaDQN

            meta = MetaDQN.load(meta, device="cpu")
        if isinstance(env, str):
            env = gym.make(env)
        _check_spaces(meta, env.observation_space, env.action_space)
        kwargs.setdefault("gamma", meta.gamma)
        kwargs.setdefault("n_steps", meta.multi_step)
        model = cls(meta.policy_class, env, policy_kwargs=dict(meta.policy_kwargs), **kwargs)
        model.policy.load_state_dict(meta.policy.state_dict())
        return model

    def _setup_model(self) -> None:
        with warnings.catch_warnings():  # SB3 warns on reload that its own saved NStepReplayBuffer is "custom"
            warnings.filterwarnings("ignore", message="`n_steps=.*is ignored")
            super()._setup_model()

    def _sample_batch(self, batch_size: int) -> ReplayBufferSamples:
        samples = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
        discounts = samples.discounts if samples.discounts is not None else th.full_like(samples.rewards, self.gamma)
        return samples._replace(rewards=samples.rewards.flatten(), dones=samples.dones.flatten(),
                                discounts=discounts.flatten(), actions=samples.actions.flatten().long())

    def _gradient_step(self, loss: th.Tensor) -> None:
        self.policy.optimizer.zero_grad()
        loss.backward()
        th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
        self.policy.optimizer.step()


class AdaptiveShapingDQN(MetaTestDQN):
    """Algorithm 2, adaptation with the advantage head: each gradient step alternates

    * eq. 10: the A head learns the *shaped* task, ``|| R' + gamma^m max_a' A(s_m, a') - A(s, a) ||^2`` with
      ``R' = R + gamma V(s') - V(s)`` from the *current* V head (:func:`shaped_n_step_reward`; the replay buffer
      stores raw rewards and shapes at sampling time);
    * eq. 11: the V head moves toward ``y = max_a A(s, a) + V(s)``, ``y`` held fixed.

    ``V(s_m) = 0`` and ``A(s_m, .) = 0`` where the window ends in a termination. ``max A(s_m, .)`` is read from the
    target network at the online network's argmax (double DQN). ``R'`` and ``y`` carry no gradient. Data are
    collected epsilon-greedy on ``A`` (``argmax A = argmax Q``).

    .. code-block:: python

        model = AdaptiveShapingDQN.from_meta("meta_dqn.zip", task.make_env(), seed=0)
        model.learn(10_000)

    :param potential_noise: if set, replace ``V`` in ``R'`` by Gaussian noise of this scale (the RANDOM NOISE
        SHAPING ablation of section 5.2); ``None`` (default) is Algorithm 2
    :param kwargs: the arguments of SB3's ``DQN``
    """

    def __init__(self, policy: str | type[MD3QNPolicy], env: GymEnv | str | None,
                 potential_noise: float | None = None, **kwargs: Any) -> None:
        self.potential_noise = potential_noise
        super().__init__(policy, env, **kwargs)

    def advantage_loss(self, samples: ReplayBufferSamples) -> th.Tensor:
        """Eq. 10 on a batch: TD loss of the A head on the shaped reward of the current V head."""
        with th.no_grad():
            value, _ = self.q_net.value_and_advantage(samples.observations)
            next_value, next_adv_online = self.q_net.value_and_advantage(samples.next_observations)
            _, next_adv_target = self.q_net_target.value_and_advantage(samples.next_observations)
            if self.potential_noise is not None:
                value = th.randn_like(value) * self.potential_noise
                next_value = th.randn_like(next_value) * self.potential_noise
            shaped = shaped_n_step_reward(samples.rewards, value, next_value, samples.dones, samples.discounts)
            target = double_dqn_targets(next_adv_online, next_adv_target, shaped, samples.dones, samples.discounts)
        _, advantage = self.q_net.value_and_advantage(samples.observations)
        return td_loss(advantage, samples.actions, target, huber=False)

    def value_loss(self, samples: ReplayBufferSamples) -> th.Tensor:
        """Eq. 11 on a batch: ``|| V(s) - y ||^2`` with ``y = max_a A(s, a) + V(s)`` held fixed."""
        value, advantage = self.q_net.value_and_advantage(samples.observations)
        y = (advantage.max(dim=-1).values + value).detach()
        return F.mse_loss(value, y)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        a_losses, v_losses = [], []
        for _ in range(gradient_steps):
            samples = self._sample_batch(batch_size)
            a_loss = self.advantage_loss(samples)
            self._gradient_step(a_loss)
            v_loss = self.value_loss(samples)
            self._gradient_step(v_loss)
            a_losses.append(a_loss.item())
            v_losses.append(v_loss.item())
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/advantage_loss", float(np.mean(a_losses)))
        self.logger.record("train/value_loss", float(np.mean(v_losses)))


class VanillaMAMLDQN(MetaTestDQN):
    """VANILLA MAML meta-testing: ordinary multi-step double Q-learning on ``Q`` (eq. 7) from theta, no shaping."""

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        losses = []
        for _ in range(gradient_steps):
            samples = self._sample_batch(batch_size)
            with th.no_grad():
                target = double_dqn_targets(self.q_net(samples.next_observations),
                                            self.q_net_target(samples.next_observations), samples.rewards,
                                            samples.dones, samples.discounts)
            loss = td_loss(self.q_net(samples.observations), samples.actions, target)
            self._gradient_step(loss)
            losses.append(loss.item())
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", float(np.mean(losses)))


def _check_spaces(meta: MultiTaskDQN, observation_space: gym.spaces.Space, action_space: gym.spaces.Space) -> None:
    """Raise ``ValueError`` naming the difference if the env's spaces are not the meta-training ones."""
    candidates = [observation_space]
    if is_image_space(observation_space, check_channels=False):
        candidates.append(VecTransposeImage.transpose_space(observation_space))  # SB3 feeds CNNs channel-first
    problems = [describe_space_mismatch(meta.observation_space, space) for space in candidates]
    if all(problem is not None for problem in problems):
        raise ValueError(f"the env's observation space differs from the meta-training one: {problems[0]}")
    problem = describe_space_mismatch(meta.action_space, action_space)
    if problem is not None:
        raise ValueError(f"the env's action space differs from the meta-training one ({problem}); adaptation needs "
                         "the A head's actions: use shaping only, PotentialShapingWrapper(env, meta.prior())")
