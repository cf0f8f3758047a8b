"""Potential-based reward shaping (Ng et al. 1999; the paper's Definition 1) as gymnasium and SB3 VecEnv wrappers.

``r' = r + gamma * Phi(s') - Phi(s)``, with ``Phi(s') = 0`` when the episode *terminates* and ``Phi(s')`` kept when it
is only *truncated* by a time limit (so time limits do not bias the shaping).

This module holds :func:`shaped_reward` (the arithmetic), :func:`resolve_potential` (a prior, a prior's path or a
callable, checked), :class:`PotentialShapingWrapper` (a gymnasium env), :class:`VecPotentialShaping` (an SB3 VecEnv)
and :class:`OuterEpisodeStatisticsWarning`. Both wrappers add a Monitor (VecMonitor) *inside* when the env has none,
so that SB3's episode statistics report the original returns; ``info["original_reward"]`` and
``get_original_reward()`` (as on SB3's ``VecNormalize``) give the original rewards. A Monitor put *outside* sums the
shaped rewards: docs/shaping.md tells which order reports what.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable
from typing import Any, SupportsFloat, Union

import gymnasium as gym
import numpy as np
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor, is_vecenv_wrapped
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from sb3_metashape.shaping.prior import Prior, check_gamma

__all__ = ["PotentialShapingWrapper", "VecPotentialShaping", "OuterEpisodeStatisticsWarning", "Potential",
           "shaped_reward", "resolve_potential"]

#: A potential: a :class:`Prior`, the path of a saved prior, or a callable mapping a batch of observations
#: (array of shape ``(n, *obs_shape)``) to ``n`` floats.
Potential = Union[Prior, str, os.PathLike, Callable[[np.ndarray], Any]]


def shaped_reward(
    reward: np.ndarray | float,
    potential: np.ndarray | float,
    next_potential: np.ndarray | float,
    terminated: np.ndarray | bool,
    gamma: float,
) -> np.ndarray | float:
    """Definition 1: ``r + gamma * Phi(s') - Phi(s)``, with ``Phi(s') = 0`` where ``terminated``.

    Computed in float64 with the same operations in the same order for one transition (``terminated`` a bool: plain
    float arithmetic, the fast path of :class:`PotentialShapingWrapper`) and for a batch (numpy, element-wise), so a
    batch gives exactly the values of its transitions one at a time.

    :param reward: original rewards
    :param potential: ``Phi(s)``
    :param next_potential: ``Phi(s')`` (ignored where terminated)
    :param terminated: true termination (not time-limit truncation)
    :param gamma: discount factor
    :return: the shaped reward: a float if ``terminated`` is a bool, else a float64 array of the broadcast shape
    """
    if isinstance(terminated, (bool, np.bool_)):
        return float(reward) + gamma * (0.0 if terminated else float(next_potential)) - float(potential)
    next_potential = np.where(terminated, 0.0, next_potential)
    return np.asarray(reward, dtype=np.float64) + gamma * next_potential - potential


def resolve_potential(
    potential: Potential, gamma: float | None, observation_space: gym.spaces.Space
) -> tuple[Callable[[np.ndarray], np.ndarray], float]:
    """Turn a :data:`Potential` into a checked batched function and its gamma.

    :param potential: a :class:`Prior`, the path of a saved prior, or a callable ``obs_batch -> n values``
    :param gamma: discount of the shaping; ``None``: the prior's (or the callable's ``gamma`` attribute)
    :param observation_space: the space of the observations the potential will see (checked against a prior's)
    :return: ``(fn, gamma)`` where ``fn(obs_batch)`` returns float64 values of shape ``(n,)`` and raises
        ``ValueError`` if the potential gives the wrong number of values (the wrappers also reject NaN and inf)
    :raises ValueError: gamma missing for a plain callable, gamma outside (0, 1], or an observation space that
        differs from a prior's
    :raises TypeError: ``potential`` is none of the above
    :raises FileNotFoundError, PriorFileError: a path that is not a loadable prior
    """
    if isinstance(potential, (str, os.PathLike)):
        potential = Prior.load(potential)
    if isinstance(potential, Prior):
        potential.check_observation_space(observation_space)
        return potential, check_gamma(potential.gamma if gamma is None else gamma)  # already float64, shape (n,)
    if not callable(potential):
        raise TypeError(f"potential must be a Prior, a path to a saved prior or a callable, got {type(potential).__name__}")
    if gamma is None:
        gamma = getattr(potential, "gamma", None)
        if gamma is None:
            raise ValueError("gamma is required when the potential is a plain callable (a Prior carries its own)")
    fn = potential

    def batched(observations: np.ndarray) -> np.ndarray:
        values = np.asarray(fn(observations), dtype=np.float64)
        if values.shape != (len(observations),):
            values = values.reshape(-1)  # e.g. (n, 1)
            if values.shape[0] != len(observations):
                raise ValueError(f"the potential returned {values.shape[0]} values for {len(observations)} "
                                 "observations")
        return values

    return batched, check_gamma(gamma)


class OuterEpisodeStatisticsWarning(UserWarning):
    """A wrapper outside :class:`PotentialShapingWrapper` recorded episode statistics from the *shaped* rewards."""


class PotentialShapingWrapper(gym.Wrapper):
    """Shape an env's reward with a potential: ``r' = r + gamma * Phi(s') - Phi(s)`` (Definition 1).

    ``Phi(s') = 0`` when ``terminated``; kept when only ``truncated``. ``info["original_reward"]`` and
    :meth:`get_original_reward` hold the unshaped reward. If the env has no
    :class:`~stable_baselines3.common.monitor.Monitor`, one is added *inside* the wrapper, so SB3 adds none outside
    and ``rollout/ep_rew_mean`` reports the original return. A wrapper put outside that writes ``info["episode"]``
    (a ``Monitor``) sums the shaped rewards: the wrapper notices at the next reset that the inner Monitor's
    ``info["episode"]`` was replaced by another return and warns, once (:class:`OuterEpisodeStatisticsWarning`).

    .. code-block:: python

        import gymnasium as gym
        from stable_baselines3 import DQN
        from sb3_metashape import PotentialShapingWrapper

        env = PotentialShapingWrapper(gym.make("CartPole-v1"), "cartpoles_prior.pt")
        DQN("MlpPolicy", env).learn(10_000)   # ep_rew_mean: original returns
        env.get_original_reward()             # the env's reward of the last step

    :param env: the env to shape
    :param potential: a :class:`Prior`, the path of a saved prior, or a callable ``obs_batch -> values``
    :param gamma: discount of the shaping; defaults to the prior's gamma; required for a plain callable
    """

    def __init__(self, env: gym.Env, potential: Potential, gamma: float | None = None) -> None:
        if not is_wrapped(env, Monitor):
            env = Monitor(env)
        super().__init__(env)
        self.potential, self.gamma = resolve_potential(potential, gamma, env.observation_space)
        self._value_of = self.potential.value if isinstance(self.potential, Prior) else self._batched_value
        self._phi = 0.0
        self._original_reward = 0.0
        self._episode_end: tuple[dict[str, Any], Any] | None = None  # (info, info["episode"]) of the last episode end
        self._warned = False

    def get_original_reward(self) -> float:
        """The env's (unshaped) reward of the last step, as SB3's ``VecNormalize.get_original_reward``; 0.0 before
        the first step."""
        return self._original_reward

    def _batched_value(self, observation: Any) -> float:
        return self.potential(np.asarray(observation)[None]).item()

    def _phi_of(self, observation: Any) -> float:
        value = self._value_of(observation)
        if not math.isfinite(value):
            raise ValueError(f"the potential returned {value} for the observation {observation!r}")
        return value

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the env and evaluate ``Phi`` of the first observation.

        :param seed: passed to the env
        :param options: passed to the env
        :return: the env's ``(observation, info)``
        """
        self._check_outer_episode_statistics()
        observation, info = self.env.reset(seed=seed, options=options)
        self._phi = self._phi_of(observation)
        return observation, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env and shape its reward.

        :param action: passed to the env
        :return: the env's ``(observation, shaped reward, terminated, truncated, info)``, with
            ``info["original_reward"]``
        """
        observation, reward, terminated, truncated, info = self.env.step(action)
        next_phi = 0.0 if terminated else self._phi_of(observation)
        shaped = shaped_reward(reward, self._phi, next_phi, bool(terminated), self.gamma)
        self._phi = next_phi
        self._original_reward = float(reward)
        info["original_reward"] = reward
        if terminated or truncated:
            self._episode_end = (info, info.get("episode"))
        return observation, shaped, terminated, truncated, info

    def _check_outer_episode_statistics(self) -> None:
        """Warn if a wrapper outside replaced the inner Monitor's ``info["episode"]`` of the last episode end."""
        if self._episode_end is None:
            return
        info, episode = self._episode_end
        self._episode_end = None
        recorded = info.get("episode")
        if not self._warned and episode is not None and (recorded is None or recorded.get("r") != episode.get("r")):
            self._warned = True
            warnings.warn(
                "a wrapper outside PotentialShapingWrapper replaced info['episode']: its episode statistics (and a "
                "Monitor's file, SB3's ep_info_buffer / rollout/ep_rew_mean) hold SHAPED returns. Put the Monitor "
                "inside: PotentialShapingWrapper(Monitor(env, filename), potential), or add none (one is added "
                "inside). See docs/shaping.md.",
                OuterEpisodeStatisticsWarning,
                stacklevel=3,
            )


class VecPotentialShaping(VecEnvWrapper):
    """:class:`PotentialShapingWrapper` for an SB3 VecEnv: the same arithmetic with one batched potential call per step.

    At an auto-reset ``Phi(s')`` is taken from ``infos[i]["terminal_observation"]``; termination versus truncation from
    ``infos[i]["TimeLimit.truncated"]`` (as SB3 VecEnvs report it). ``infos[i]["original_reward"]`` and
    :meth:`get_original_reward` hold the unshaped rewards. If the sub-envs have no Monitor and the VecEnv no
    VecMonitor, a VecMonitor is added *inside*, so logged returns are the original ones; a VecMonitor put outside sums
    the shaped rewards (docs/shaping.md).

    With a potential whose values do not depend on the batch (a numpy function of each observation), the results
    equal those of :class:`PotentialShapingWrapper` on each sub-env bit for bit, as long as the original rewards are
    float32 numbers (DummyVecEnv stores rewards as float32 before any VecEnv wrapper sees them). A :class:`Prior`
    agrees to float32 rounding.

    .. code-block:: python

        from stable_baselines3.common.env_util import make_vec_env
        venv = VecPotentialShaping(make_vec_env("CartPole-v1", n_envs=8), prior)
        venv.get_original_reward()   # shape (8,): the envs' rewards of the last step

    :param venv: the VecEnv to shape
    :param potential: a :class:`Prior`, the path of a saved prior, or a callable ``obs_batch -> values``
    :param gamma: discount of the shaping; defaults to the prior's gamma; required for a plain callable
    """

    def __init__(self, venv: VecEnv, potential: Potential, gamma: float | None = None) -> None:
        if not is_vecenv_wrapped(venv, VecMonitor) and not any(venv.env_is_wrapped(Monitor)):
            venv = VecMonitor(venv)
        super().__init__(venv)
        self.potential, self.gamma = resolve_potential(potential, gamma, venv.observation_space)
        self._phi = np.zeros(self.num_envs)
        self._original_rewards = np.zeros(self.num_envs, dtype=np.float32)

    def get_original_reward(self) -> np.ndarray:
        """The envs' (unshaped) rewards of the last step, shape ``(n_envs,)``, as SB3's
        ``VecNormalize.get_original_reward`` (a copy); zeros before the first step."""
        return self._original_rewards.copy()

    def reset(self) -> np.ndarray:
        """Reset all envs and evaluate ``Phi`` of their first observations (one potential call).

        :return: the first observations
        """
        observations = self.venv.reset()
        self._phi = self._potential_of(observations)
        return observations

    def step_wait(self) -> VecEnvStepReturn:
        """Step all envs and shape their rewards (one potential call).

        :return: ``(observations, shaped rewards, dones, infos)``, with ``infos[i]["original_reward"]``
        """
        observations, rewards, dones, infos = self.venv.step_wait()
        done_idx = np.flatnonzero(dones)
        truncated = np.array([infos[i].get("TimeLimit.truncated", False) for i in range(self.num_envs)], dtype=bool)
        terminated = dones & ~truncated
        # One batched call: Phi of every next state (terminal observations where an episode ended) and, for the envs
        # that auto-reset, Phi of the new first observation.
        batch = observations
        if done_idx.size:
            next_states = np.array(observations, copy=True)
            for i in done_idx:
                if "terminal_observation" not in infos[i]:
                    raise KeyError(f"env {i} ended an episode without infos[{i}]['terminal_observation']")
                next_states[i] = infos[i]["terminal_observation"]
            batch = np.concatenate([next_states, observations[done_idx]])
        values = self._potential_of(batch)
        next_phi = values[: self.num_envs]
        shaped = shaped_reward(rewards, self._phi, next_phi, terminated, self.gamma)
        self._phi = next_phi.copy()
        self._phi[done_idx] = values[self.num_envs:]
        for i in range(self.num_envs):
            infos[i]["original_reward"] = float(rewards[i])
        self._original_rewards = rewards
        return observations, shaped.astype(rewards.dtype), dones, infos

    def _potential_of(self, observations: np.ndarray) -> np.ndarray:
        values = self.potential(observations)
        if not np.isfinite(values).all():
            raise ValueError(f"the potential returned non-finite values {values}")
        return values
