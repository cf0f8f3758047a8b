"""Two one-step tasks with opposite best actions: the smallest test of whether an agent tells tasks apart."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sb3_metashape.tasks.base import TaskSampler

__all__ = ["TwoArmedBandits"]


class TwoArmedBandits(TaskSampler):
    """One-step tasks: pull arm 0 or 1; the good arm (reward 1, else 0) is ``index % 2``."""

    def __init__(self) -> None:
        super().__init__("bandits", gamma=0.99)

    def _params(self, index: int) -> dict[str, Any]:
        return {"good": index % 2}

    def _param_key(self, params: dict[str, Any]) -> Any:
        return params["good"]

    def _max_distinct_tasks(self) -> int:
        return 2

    def make_env(self, task: Any) -> gym.Env:
        return _Bandit(task.params["good"])

    @property
    def observation_space(self) -> gym.spaces.Space:
        return gym.spaces.Box(0.0, 1.0, (1,), np.float32)

    @property
    def action_space(self) -> gym.spaces.Space:
        return gym.spaces.Discrete(2)


class _Bandit(gym.Env):
    observation_space = gym.spaces.Box(0.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, good: int) -> None:
        self.good = good

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.ones(1, np.float32), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        return np.ones(1, np.float32), float(action == self.good), True, False, {}
