"""``MetaBatchVecEnv``: a VecEnv over a task sampler that draws a fresh meta-batch every ``steps_per_task`` steps.

It lets any stock SB3 off-policy algorithm (e.g. :class:`~sb3_metashape.rainbow.Rainbow`) train on a task
distribution with the collection schedule of :class:`~sb3_metashape.MetaDQN`: ``num_envs`` tasks side by side, new
tasks each iteration. At a swap every env reports ``done`` with ``TimeLimit.truncated`` (the cut is a time limit, not
a termination) and its last observation in ``terminal_observation``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from sb3_metashape.tasks.base import TaskSampler, as_rng

__all__ = ["MetaBatchVecEnv"]


class MetaBatchVecEnv(VecEnv):
    """``num_envs`` tasks of ``sampler`` stepped together, redrawn every ``steps_per_task`` steps.

    :param sampler: the tasks to draw from
    :param num_envs: tasks per meta-batch
    :param steps_per_task: steps of each meta-batch before the next is drawn
    :param seed: seed of the task draws and of the envs
    """

    def __init__(self, sampler: TaskSampler, num_envs: int, steps_per_task: int, seed: int | None = None) -> None:
        if steps_per_task < 1:
            raise ValueError(f"steps_per_task must be >= 1, got {steps_per_task}")
        self.sampler = sampler
        self.steps_per_task = steps_per_task
        self.rng = as_rng(seed)
        self.render_mode = None
        self.venv: VecEnv | None = None
        self.tasks: list = []
        self._steps = 0
        super().__init__(num_envs, sampler.observation_space, sampler.action_space)

    def _draw(self) -> VecEnvObs:
        if self.venv is not None:
            self.venv.close()
        self.tasks = self.sampler.sample(self.num_envs, self.rng)
        self.venv = self.sampler.make_vec_env(self.tasks)
        self.venv.seed(int(self.rng.integers(2**31 - 1)))
        self._steps = 0
        return self.venv.reset()

    def reset(self) -> VecEnvObs:
        return self._draw()

    def step_async(self, actions: np.ndarray) -> None:
        assert self.venv is not None, "reset() first"
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        assert self.venv is not None
        obs, rewards, dones, infos = self.venv.step_wait()
        self._steps += 1
        if self._steps >= self.steps_per_task:
            for i in range(self.num_envs):
                if not dones[i]:
                    infos[i]["terminal_observation"] = obs[i]
                    infos[i]["TimeLimit.truncated"] = True
            dones = np.ones_like(dones)
            obs = self._draw()
        for i, task in enumerate(self.tasks):
            infos[i]["task_id"] = task.task_id
        return obs, rewards, dones, infos

    def close(self) -> None:
        if self.venv is not None:
            self.venv.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise NotImplementedError("MetaBatchVecEnv has no per-env attributes")

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
        raise NotImplementedError("MetaBatchVecEnv has no per-env methods")

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        if self.venv is None:
            self._draw()
        assert self.venv is not None
        return self.venv.env_is_wrapped(wrapper_class, indices)

    def seed(self, seed: int | None = None) -> list[int | None]:
        if seed is not None:
            self.rng = as_rng(seed)
        return [seed] * self.num_envs
