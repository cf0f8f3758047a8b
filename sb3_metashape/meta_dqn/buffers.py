"""Replay storage for multi-task training: one ring buffer per task (Alg. 1's ``D_i``) in shared arrays.

Every task owns a *slot*: a ring of ``buffer_size`` transitions inside arrays of shape ``(slots, buffer_size, ...)``.
One VecEnv step of the meta-batch is stored with one scatter (env ``i`` -> the slot of task ``i``), and the batches
of all tasks of a meta-update are drawn, n-step returns included, with one vectorised gather. Data persist across
meta-iterations, so a task met again reuses its old transitions (off-policy reuse).

With ``shared=True`` (naive averaging) the slots are the env columns of the VecEnv, as in SB3's own buffer: all
tasks' data go to one pool.

The n-step arithmetic is SB3's ``NStepReplayBuffer``'s: a window stops at the first done or time-limit cut,
``rewards`` is the discounted reward sum over the window, ``discounts = gamma ** window_length`` and ``dones`` is 1
only for a true termination.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn
from stable_baselines3.common.buffers import ReplayBufferSamples
from stable_baselines3.common.preprocessing import get_action_dim, get_obs_shape
from stable_baselines3.common.utils import get_device

__all__ = ["TaskReplayBuffers", "TransitionSet", "recent_rows"]

#: the arrays that hold one row per slot
_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts", "pos", "full")


class TaskReplayBuffers:
    """Per-task n-step replay rings behind SB3's ``ReplayBuffer.add`` interface.

    :param buffer_size: capacity of each task's ring (transitions)
    :param observation_space: observation space
    :param action_space: action space
    :param device: torch device of sampled batches
    :param n_envs: number of envs of the meta-batch VecEnv
    :param optimize_memory_usage: not supported
    :param n_steps: multi-step return length
    :param gamma: discount of the n-step returns
    :param shared: one pool for all tasks (naive averaging): the slots are the env columns
    :param n_tasks: how many distinct tasks will be stored, if known (the train split's size): the slots for all of
        them are allocated at once (``np.zeros``: memory is committed as rows are written), instead of doubling and
        copying the arrays as new tasks come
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
        n_tasks: int | None = None,
    ) -> None:
        if optimize_memory_usage:
            raise ValueError("TaskReplayBuffers does not support optimize_memory_usage")
        if buffer_size < n_steps:
            raise ValueError(f"buffer_size ({buffer_size}) must be >= n_steps ({n_steps})")
        self.buffer_size = buffer_size
        self.observation_space = observation_space
        self.action_space = action_space
        self.device = get_device(device)
        self.n_envs = n_envs
        self.n_steps = n_steps
        self.gamma = gamma
        self.shared = shared
        self.obs_shape = get_obs_shape(observation_space)
        self.action_dim = get_action_dim(action_space)
        self.slots: dict[str, int] = {}
        self.current: np.ndarray = np.arange(n_envs) if shared else np.zeros(0, dtype=np.int64)
        self._allocate(n_envs if shared or n_tasks is None else max(n_envs, n_tasks))
        if shared:
            self.slots = {f"env{i}": i for i in range(n_envs)}

    # --- storage ------------------------------------------------------------------------------------------
    def _allocate(self, capacity: int) -> None:
        size = self.buffer_size
        obs_dtype = self.observation_space.dtype
        self.observations = np.zeros((capacity, size, *self.obs_shape), dtype=obs_dtype)
        self.next_observations = np.zeros((capacity, size, *self.obs_shape), dtype=obs_dtype)
        self.actions = np.zeros((capacity, size, self.action_dim), dtype=self.action_space.dtype)
        self.rewards = np.zeros((capacity, size), dtype=np.float32)
        self.dones = np.zeros((capacity, size), dtype=bool)
        self.timeouts = np.zeros((capacity, size), dtype=bool)
        self.pos = np.zeros(capacity, dtype=np.int64)
        self.full = np.zeros(capacity, dtype=bool)

    def _resize(self, capacity: int, stored: dict[str, np.ndarray]) -> None:
        """Allocate ``capacity`` slots and copy ``stored`` (arrays by name, for the first slots) into them."""
        self._allocate(capacity)
        for name, array in stored.items():
            getattr(self, name)[: len(array)] = array

    def _grow(self) -> None:
        """Double the number of slots, keeping what is stored."""
        self._resize(2 * len(self.pos), {name: getattr(self, name) for name in _ARRAYS})

    def __getstate__(self) -> dict[str, Any]:
        # Pickle (checkpoints) only the slots in use, not the ones allocated for tasks not met yet.
        state = dict(self.__dict__)
        used = len(self.slots)
        state.update({name: state[name][:used] for name in _ARRAYS}, capacity=len(self.pos))
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        capacity = state.pop("capacity")
        stored = {name: state.pop(name) for name in _ARRAYS}
        self.__dict__.update(state)
        self._resize(capacity, stored)

    def slot(self, key: str) -> int:
        """The slot of ``key`` (a task id; ``"env<i>"`` when shared), created on first use."""
        if key not in self.slots:
            if self.shared:
                raise KeyError(f"shared buffers have env slots env0..env{self.n_envs - 1}, not {key!r}")
            if len(self.slots) == len(self.pos):
                self._grow()
            self.slots[key] = len(self.slots)
        return self.slots[key]

    def set_tasks(self, task_ids: list[str]) -> None:
        """Route env ``i`` of the next transitions to task ``task_ids[i]`` (ignored when shared)."""
        if len(task_ids) != self.n_envs:
            raise ValueError(f"expected {self.n_envs} tasks (one per env), got {len(task_ids)}")
        if not self.shared:
            self.current = np.array([self.slot(task_id) for task_id in task_ids], dtype=np.int64)

    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, reward: np.ndarray, done: np.ndarray,
            infos: list[dict[str, Any]]) -> None:
        """Store one VecEnv step (SB3's ``ReplayBuffer.add`` signature), one scatter for all envs."""
        slots = self.current
        rows = self.pos[slots]
        self.observations[slots, rows] = np.asarray(obs).reshape(len(slots), *self.obs_shape)
        self.next_observations[slots, rows] = np.asarray(next_obs).reshape(len(slots), *self.obs_shape)
        self.actions[slots, rows] = np.asarray(action).reshape(len(slots), self.action_dim)
        self.rewards[slots, rows] = reward
        self.dones[slots, rows] = done
        self.timeouts[slots, rows] = [info.get("TimeLimit.truncated", False) for info in infos]
        self.pos[slots] = (rows + 1) % self.buffer_size
        self.full[slots] |= self.pos[slots] == 0

    def end_collection(self) -> None:
        """Mark the last stored step of each current slot as a time-limit cut.

        Collection stops mid-episode at the end of a meta-iteration and the next data of the same slot start a new
        episode: n-step windows must not run across the cut, and the target still bootstraps from it.
        """
        slots = self.current[self.size_of(self.current) > 0]
        last = (self.pos[slots] - 1) % self.buffer_size
        cut = ~self.dones[slots, last]
        self.timeouts[slots, last] |= cut
        self.dones[slots, last] |= cut

    # --- reading ------------------------------------------------------------------------------------------
    def size_of(self, slots: np.ndarray) -> np.ndarray:
        return np.where(self.full[slots], self.buffer_size, self.pos[slots])

    def size(self, key: str | None = None) -> int:
        """Transitions stored for ``key`` (all, if ``None``)."""
        if key is None:
            return int(self.size_of(np.arange(len(self.slots))).sum())
        return int(self.size_of(np.array([self.slots[key]]))[0]) if key in self.slots else 0

    def sample(self, keys: list[str], batch_size: int) -> ReplayBufferSamples:
        """``batch_size`` n-step transitions of each of ``keys`` in one gather; rows ``k*batch_size...`` are key ``k``.

        :param keys: task ids (env slots ``"env<i>"`` when shared); a key may repeat
        :param batch_size: transitions per key
        """
        slots = np.array([self.slots[key] for key in keys], dtype=np.int64)
        sizes = self.size_of(slots)
        if (sizes == 0).any():
            raise ValueError(f"no data stored yet for {[k for k, s in zip(keys, sizes) if s == 0]}")
        slot = np.repeat(slots, batch_size)
        start = np.random.randint(0, np.repeat(sizes, batch_size)).astype(np.int64)
        return self._get_samples(slot, start)

    def recent(self, keys: list[str], length: int) -> ReplayBufferSamples:
        """The ``length`` newest n-step transitions of each of ``keys``, oldest first (MQL's history); a key with
        fewer stored repeats its oldest. Rows ``k*length...`` are key ``k``."""
        slots = np.array([self.slots[key] for key in keys], dtype=np.int64)
        if (self.size_of(slots) == 0).any():
            raise ValueError(f"no data stored yet for {[k for k, s in zip(keys, self.size_of(slots)) if s == 0]}")
        return self._get_samples(np.repeat(slots, length), recent_rows(self.pos[slots], self.full[slots], length,
                                                                        self.buffer_size).ravel())

    def _get_samples(self, slot: np.ndarray, start: np.ndarray) -> ReplayBufferSamples:
        """The n-step transitions starting at row ``start[j]`` of slot ``slot[j]``."""
        window = (start[:, None] + np.arange(self.n_steps)[None, :]) % self.buffer_size
        dones = self.dones[slot[:, None], window]
        stops = dones | self.timeouts[slot[:, None], window]
        # the newest entry of a ring ends every window that reaches it (its successor is not stored yet)
        stops |= window == ((self.pos[slot] - 1) % self.buffer_size)[:, None]
        first_stop = np.where(stops.any(axis=1), stops.argmax(axis=1), self.n_steps - 1)
        mask = np.arange(self.n_steps)[None, :] <= first_stop[:, None]
        discounts = self.gamma ** np.arange(self.n_steps, dtype=np.float32)
        rewards = (self.rewards[slot[:, None], window] * discounts * mask).sum(axis=1)
        last = window[np.arange(len(slot)), first_stop]
        terminal = self.dones[slot, last] & ~self.timeouts[slot, last]
        to_torch = lambda array: th.as_tensor(array, device=self.device)  # noqa: E731
        return ReplayBufferSamples(
            observations=to_torch(self.observations[slot, start]),
            actions=to_torch(self.actions[slot, start]),
            next_observations=to_torch(self.next_observations[slot, last]),
            dones=to_torch(terminal.astype(np.float32)[:, None]),
            rewards=to_torch(rewards.astype(np.float32)[:, None]),
            discounts=to_torch((self.gamma ** (first_stop + 1)).astype(np.float32)[:, None]),
        )


def recent_rows(pos: np.ndarray | int, full: np.ndarray | bool, length: int, buffer_size: int) -> np.ndarray:
    """Ring-buffer rows of the ``length`` newest entries, oldest first, ``(..., length)`` for each ``(pos, full)``;
    a ring not yet full repeats its row 0 where it has fewer."""
    rows = np.asarray(pos)[..., None] - length + np.arange(length)
    return np.where(np.asarray(full)[..., None], rows % buffer_size, np.maximum(rows, 0)).astype(np.int64)


class TransitionSet(nn.Module):
    """Transitions kept in a model's state dict (saved and loaded with it, whatever their number), e.g. MQL's sample
    of the meta-training data that meta-testing reweights.

    Example::

        kept = TransitionSet()
        kept.store(buffer.sample(["task-0"], 100))
        kept.samples()  # the ReplayBufferSamples back, as tensors of the module's device
    """

    def __init__(self) -> None:
        super().__init__()
        for name in ReplayBufferSamples._fields:
            self.register_buffer(name, th.zeros(0))

    def __len__(self) -> int:
        return len(self.observations)

    def store(self, samples: ReplayBufferSamples) -> None:
        """Keep ``samples`` (detached copies)."""
        for name in ReplayBufferSamples._fields:
            value = getattr(samples, name)
            setattr(self, name, th.zeros(0) if value is None else value.detach().clone())

    def samples(self, rows: th.Tensor | np.ndarray | slice = slice(None)) -> ReplayBufferSamples:
        """The kept transitions (``rows`` of them)."""
        return ReplayBufferSamples(*(getattr(self, name)[rows] for name in ReplayBufferSamples._fields))

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        for name in ReplayBufferSamples._fields:  # take the saved sizes, then let torch copy and check the rest
            if prefix + name in state_dict:
                setattr(self, name, th.empty_like(state_dict[prefix + name]))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
