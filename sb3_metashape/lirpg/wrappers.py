"""LIRPG-META's meta-testing: a learned intrinsic reward in place of the env's."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch as th
from torch import nn

__all__ = ["IntrinsicReward", "IntrinsicRewardWrapper"]


class IntrinsicReward:
    """A learned reward ``r(s, a, s')`` of one transition of a task's env.

    :param reward_net: ``(observations, actions, next observations) -> rewards`` on the algorithm's observations
    :param observation_space: the env's (raw) observation space
    :param transpose_images: the network reads channel-first images and the env gives channel-last ones
    """

    def __init__(self, reward_net: nn.Module, observation_space: gym.spaces.Space, transpose_images: bool) -> None:
        self.reward_net = reward_net.eval()
        self.observation_space, self.transpose_images = observation_space, transpose_images
        self.device = next(reward_net.parameters()).device

    def _tensor(self, observation: np.ndarray) -> th.Tensor:
        x = th.as_tensor(np.asarray(observation), device=self.device)[None]
        return x.permute(0, 3, 1, 2) if self.transpose_images else x

    def __call__(self, observation: np.ndarray, action: Any, next_observation: np.ndarray) -> float:
        with th.no_grad():
            reward = self.reward_net(self._tensor(observation), th.as_tensor([int(action)], device=self.device),
                                     self._tensor(next_observation))
        return float(reward[0])


class IntrinsicRewardWrapper(gym.Wrapper):
    """Replace the env's reward with a learned one, ``r(s, a, s')``; ``info["extrinsic_reward"]`` keeps the env's.

    The agent then learns from the learned reward only (LIRPG-META's meta-testing); evaluate it on the unwrapped env.

    .. code-block:: python

        env = IntrinsicRewardWrapper(task.make_env(), meta.intrinsic_reward())
        DQN("MlpPolicy", env).learn(20_000)

    :param env: the task's env
    :param reward: the learned reward of one transition
    """

    def __init__(self, env: gym.Env, reward: IntrinsicReward) -> None:
        super().__init__(env)
        self.reward = reward
        self._observation: Any = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self._observation, info = self.env.reset(**kwargs)
        return self._observation, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        intrinsic = self.reward(self._observation, action, observation)
        self._observation = observation
        return observation, intrinsic, terminated, truncated, {**info, "extrinsic_reward": reward}
