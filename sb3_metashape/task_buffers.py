"""Replay storage for multi-task training: one buffer per task (Alg. 1's ``D_i``) or one shared buffer.

The buffer is handed to SB3's ``collect_rollouts`` like a normal replay buffer; env ``i`` of the current meta-batch
VecEnv is routed to the buffer of task ``i`` (:meth:`TaskReplayBuffers.set_tasks`). Data persist across
meta-iterations, so a task met again reuses its old transitions (off-policy reuse).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples

__all__ = ["TaskReplayBuffers"]

SHARED = "__shared__"


class TaskReplayBuffers:
    """Per-task (or shared) n-step replay buffers behind one ``add`` interface.

    :param buffer_size: capacity of each task's buffer (transitions); of each column of the shared buffer
    :param observation_space: observation space
    :param action_space: action space
    :param device: torch device of sampled batches
    :param n_envs: number of envs of the meta-batch VecEnv (one column each in the shared buffer)
    :param optimize_memory_usage: not supported (n-step buffers store next observations)
    :param n_steps: multi-step return length
    :param gamma: discount of the n-step returns
    :param shared: one buffer for all tasks (naive averaging) instead of one per task
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        gamma: float = 0.99,
        shared: bool = False,
    ) -> None:
        if optimize_memory_usage:
            raise ValueError("TaskReplayBuffers does not support optimize_memory_usage")
        self.buffer_size = buffer_size
        self.observation_space = observation_space
        self.action_space = action_space
        self.device = device
        self.n_envs = n_envs
        self.n_steps = n_steps
        self.gamma = gamma
        self.shared = shared
        self.buffers: dict[str, ReplayBuffer] = {}
        self.current: list[str] = []

    def _make(self, n_envs: int) -> ReplayBuffer:
        kwargs: dict[str, Any] = dict(device=self.device, n_envs=n_envs, handle_timeout_termination=True)
        if self.n_steps > 1:
            return NStepReplayBuffer(self.buffer_size, self.observation_space, self.action_space,
                                     n_steps=self.n_steps, gamma=self.gamma, **kwargs)
        return ReplayBuffer(self.buffer_size, self.observation_space, self.action_space, **kwargs)

    def buffer(self, task_id: str) -> ReplayBuffer:
        """The buffer holding ``task_id``'s transitions (the shared buffer when ``shared``)."""
        key = SHARED if self.shared else task_id
        if key not in self.buffers:
            self.buffers[key] = self._make(self.n_envs if self.shared else 1)
        return self.buffers[key]

    def set_tasks(self, task_ids: list[str]) -> None:
        """Route env ``i`` of the next transitions to ``task_ids[i]``."""
        if len(task_ids) != self.n_envs:
            raise ValueError(f"expected {self.n_envs} tasks (one per env), got {len(task_ids)}")
        self.current = list(task_ids)

    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, reward: np.ndarray, done: np.ndarray,
            infos: list[dict[str, Any]]) -> None:
        """Store one VecEnv step (SB3's ``ReplayBuffer.add`` signature)."""
        if self.shared:
            self.buffer(SHARED).add(obs, next_obs, action, reward, done, infos)
            return
        for i, task_id in enumerate(self.current):
            self.buffer(task_id).add(obs[i:i + 1], next_obs[i:i + 1], action[i:i + 1], reward[i:i + 1],
                                     done[i:i + 1], infos[i:i + 1])

    def end_collection(self) -> None:
        """Mark the last stored step of each current task as a time-limit cut.

        Collection stops mid-episode at the end of a meta-iteration; the next data of the same task (or column)
        starts a new episode, so n-step returns must not run across the cut, and the target still bootstraps.
        """
        keys = [SHARED] if self.shared else self.current
        for key in set(keys):
            buffer = self.buffers.get(key)
            if buffer is None or (buffer.pos == 0 and not buffer.full):
                continue
            last = (buffer.pos - 1) % buffer.buffer_size
            cut = ~buffer.dones[last].astype(bool)
            buffer.timeouts[last] = np.logical_or(buffer.timeouts[last], cut)
            buffer.dones[last] = np.logical_or(buffer.dones[last], cut)

    def size(self, task_id: str | None = None) -> int:
        """Transitions stored for ``task_id`` (all tasks if ``None``)."""
        if task_id is None:
            return sum(b.size() * b.n_envs for b in self.buffers.values())
        return self.buffer(task_id).size() * self.buffer(task_id).n_envs

    def sample(self, task_id: str, batch_size: int) -> ReplayBufferSamples:
        """A batch of (n-step) transitions of ``task_id`` (of all tasks when shared)."""
        return self.buffer(task_id).sample(batch_size)
