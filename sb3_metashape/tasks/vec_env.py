"""``ArrayVecEnv``: the VecEnv base of the domains' fast ``make_vec_env``, all envs stepped as numpy arrays."""

from __future__ import annotations

import abc
import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

__all__ = ["ArrayVecEnv"]


class ArrayVecEnv(VecEnv):
    """A VecEnv whose envs are stepped together as numpy arrays (the fast path of :meth:`TaskSampler.make_vec_env`).

    It follows the conventions of a :class:`DummyVecEnv` of :class:`Monitor`-wrapped envs: a finished env is reset
    at once and its last observation is kept in ``info["terminal_observation"]``, ``info["TimeLimit.truncated"]``
    tells a time-limit ending apart, ``info["episode"] = {"r", "l", "t"}`` (with ``monitor=True``) feeds SB3's
    ``ep_info_buffer``, and :meth:`seed` seeds env ``i`` with ``seed + i`` at the next :meth:`reset`, drawing from the
    same generator as the gymnasium env's ``reset(seed=seed + i)``. Reset ``options`` are not supported.

    Subclasses keep the state of all envs in arrays and implement :meth:`_reset_envs`, :meth:`_advance` and
    :meth:`_observe`. The envs have no objects of their own: :meth:`get_attr` reads an attribute of this VecEnv.

    :param num_envs: number of envs
    :param observation_space: observation space of one env
    :param action_space: action space of one env
    :param max_episode_steps: episodes are truncated after this many steps
    :param monitor: whether to report finished episodes in ``info["episode"]`` as :class:`Monitor` does
    """

    def __init__(
        self,
        num_envs: int,
        observation_space: gym.spaces.Space,
        action_space: gym.spaces.Space,
        max_episode_steps: int,
        monitor: bool = True,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"need at least one env, got {num_envs}")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.render_mode = None
        super().__init__(num_envs, observation_space, action_space)
        self.max_episode_steps = int(max_episode_steps)
        self.monitor = monitor
        self.np_randoms: list[np.random.Generator | None] = [None] * num_envs
        self._elapsed = np.zeros(num_envs, dtype=np.int64)
        self._returns = np.zeros(num_envs, dtype=np.float64)
        self._t_start = time.time()
        self._actions: np.ndarray | None = None

    # --- what a domain defines -------------------------------------------------------------------------
    @abc.abstractmethod
    def _reset_envs(self, indices: np.ndarray) -> None:
        """Put the envs ``indices`` in an initial state, drawing any randomness from ``self.np_randoms[i]``."""

    @abc.abstractmethod
    def _advance(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply ``actions`` (one per env) to all envs; return the rewards and the ``terminated`` flags."""

    @abc.abstractmethod
    def _observe(self) -> np.ndarray:
        """A new array holding the current observation of every env."""

    # --- the VecEnv surface ----------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        if any(self._options):
            raise ValueError(f"{type(self).__name__} does not support reset options, got {self._options}")
        for i, seed in enumerate(self._seeds):
            if seed is not None or self.np_randoms[i] is None:
                self.np_randoms[i] = seeding.np_random(seed)[0]
        self._reset_envs(np.arange(self.num_envs))
        self._elapsed[:] = 0
        self._returns[:] = 0.0
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return self._observe()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_async must be called before step_wait")
        rewards, terminated = self._advance(self._actions)
        self._actions = None
        self._elapsed += 1
        self._returns += rewards
        truncated = self._elapsed >= self.max_episode_steps
        dones = terminated | truncated
        obs = self._observe()
        infos: list[dict[str, Any]] = [
            {"TimeLimit.truncated": bool(trunc and not term)} for term, trunc in zip(terminated, truncated)
        ]
        finished = np.flatnonzero(dones)
        if finished.size:
            now = time.time()
            for i in finished:
                infos[i]["terminal_observation"] = obs[i]
                if self.monitor:
                    infos[i]["episode"] = {
                        "r": round(float(self._returns[i]), 6),
                        "l": int(self._elapsed[i]),
                        "t": round(now - self._t_start, 6),
                    }
            self._reset_envs(finished)
            self._elapsed[finished] = 0
            self._returns[finished] = 0.0
            obs = self._observe()  # a new array: the terminal observations above stay untouched
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute ``attr_name`` of this VecEnv, once per env in ``indices`` (the envs share it)."""
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Not supported: the envs have no objects of their own."""
        raise NotImplementedError(
            f"{type(self).__name__} keeps its envs as arrays and cannot set {attr_name!r} per env"
        )

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Not supported: the envs have no objects of their own."""
        raise NotImplementedError(
            f"{type(self).__name__} keeps its envs as arrays and has no env method {method_name!r}"
        )

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """Whether each env counts as wrapped in ``wrapper_class``: only :class:`Monitor` (with ``monitor=True``)."""
        wrapped = self.monitor and issubclass(Monitor, wrapper_class)
        return [wrapped for _ in self._get_indices(indices)]
