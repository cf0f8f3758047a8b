"""``MetaTestDQN``: the single-task DQN that meta-testing methods start from a meta-trained theta."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples
from stable_baselines3.common.vec_env import VecTransposeImage
from stable_baselines3.dqn import DQN

from sb3_metashape.common.saved import saved_algorithm, subclasses
from sb3_metashape.context.policies import TaskConditionedMD3QNPolicy
from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN
from sb3_metashape.meta_dqn.policies import CnnPolicy, MD3QNPolicy, MlpPolicy
from sb3_metashape.shaping.prior import describe_space_mismatch

__all__ = ["MetaTestDQN", "TaskInference"]

SelfMetaTestDQN = TypeVar("SelfMetaTestDQN", bound="MetaTestDQN")


class MetaTestDQN(DQN):
    """Single-task DQN that starts from a meta-trained MD3QN (``phi_j <- theta``) with a fresh replay buffer.

    Build it with :meth:`from_meta`; then the usual SB3 surface (``learn``, ``predict``, ``save``/``load``).
    Subclasses define the update. Targets use a target network (``target_update_interval``, as SB3's DQN).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}
    policy: MD3QNPolicy
    #: the policy class of a network that takes a task variable z, where this class needs one (PEARL's, MQL's)
    context_policy: ClassVar[type[TaskConditionedMD3QNPolicy] | None] = None

    def __init__(self, policy: str | type[MD3QNPolicy], env: GymEnv | str | None, learning_rate: float = 1e-3,
                 n_steps: int = 3, exploration_initial_eps: float = 0.1, **kwargs: Any) -> None:
        super().__init__(policy, env, learning_rate=learning_rate, n_steps=n_steps,
                         exploration_initial_eps=exploration_initial_eps, **kwargs)

    @classmethod
    def from_meta(cls: type[SelfMetaTestDQN], meta: MultiTaskDQN | str | Path, env: GymEnv | str,
                  **kwargs: Any) -> SelfMetaTestDQN:
        """Start from the parameters theta of a meta-trained model (or the path of its saved zip).

        :param meta: a :class:`~sb3_metashape.MetaDQN` (or another ``MultiTaskDQN``) or the path of its ``.zip``,
            loaded as the class that saved it (a :class:`~sb3_metashape.NaiveAveragingDQN` zip as one)
        :param env: the new task's env; its spaces must be the meta-training ones (for another action space use
            shaping-only: ``PotentialShapingWrapper(env, meta.prior())``)
        :param kwargs: arguments of this class; ``gamma`` and ``n_steps`` (and :meth:`_defaults_from_meta`'s others)
            default to the meta model's
        :raises ValueError: the env's spaces differ from the meta model's, the zip is not a saved ``MultiTaskDQN``, or
            its network does (not) take a task variable where this class needs one (not)
        """
        if isinstance(meta, (str, Path)):
            meta = saved_algorithm(meta, subclasses(MultiTaskDQN),
                                   "meta-testing starts from a meta-trained MultiTaskDQN").load(meta, device="cpu")
        if isinstance(env, str):
            env = gym.make(env)
        _check_spaces(meta, env.observation_space, env.action_space)
        needed = cls.context_policy
        if not (isinstance(meta.policy, needed) if needed is not None
                else not isinstance(meta.policy, TaskConditionedMD3QNPolicy)):
            raise ValueError(f"{cls.__name__} cannot start from a {type(meta).__name__}: "
                             + ("its network takes a task variable z" if needed is None
                                else f"its network takes no task variable z of the kind a {needed.__name__} reads"))
        kwargs = {**cls._defaults_from_meta(meta), **kwargs}
        model = cls(meta.policy_class, env, policy_kwargs=dict(meta.policy_kwargs), **kwargs)
        model.policy.load_state_dict(meta.policy.state_dict())
        return model

    @classmethod
    def _defaults_from_meta(cls, meta: MultiTaskDQN) -> dict[str, Any]:
        """Arguments that default to the meta model's: ``gamma`` and ``n_steps``."""
        return {"gamma": meta.gamma, "n_steps": meta.multi_step}

    def _setup_model(self) -> None:
        with warnings.catch_warnings():  # SB3 warns on reload that its own saved NStepReplayBuffer is "custom"
            warnings.filterwarnings("ignore", message="`n_steps=.*is ignored")
            super()._setup_model()

    def _sample_batch(self, batch_size: int) -> ReplayBufferSamples:
        return self._as_batch(self.replay_buffer.sample(batch_size, env=self._vec_normalize_env))  # type: ignore[union-attr]

    def _as_batch(self, samples: ReplayBufferSamples) -> ReplayBufferSamples:
        """Flat rewards, dones, discounts (``gamma`` without n-step returns) and long actions."""
        discounts = samples.discounts if samples.discounts is not None else th.full_like(samples.rewards, self.gamma)
        return samples._replace(rewards=samples.rewards.flatten(), dones=samples.dones.flatten(),
                                discounts=discounts.flatten(), actions=samples.actions.flatten().long())

    def _gradient_step(self, loss: th.Tensor) -> None:
        self.policy.optimizer.zero_grad()
        loss.backward()
        th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
        self.policy.optimizer.step()


class TaskInference:
    """A :class:`MetaTestDQN` mixin for a network that takes a task variable ``z``: :meth:`infer_task_variable` sets
    the ``z`` the agent acts with at construction (so that a fresh or loaded agent can act), at the start of each
    ``learn`` and whenever an episode ends."""

    def infer_task_variable(self) -> th.Tensor:
        """Set the ``z`` the agent acts with, from the task's stored transitions; return it."""
        raise NotImplementedError

    def _setup_model(self) -> None:
        super()._setup_model()  # type: ignore[misc]
        self.infer_task_variable()

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        result = super()._setup_learn(*args, **kwargs)  # type: ignore[misc]
        self.infer_task_variable()
        return result

    def _store_transition(self, replay_buffer: ReplayBuffer, buffer_action: np.ndarray, new_obs: Any,
                          reward: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)  # type: ignore[misc]
        if np.any(dones):  # an episode just ended: the next one acts with a new z
            self.infer_task_variable()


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
