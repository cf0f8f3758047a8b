"""Procgen CoinRun as a task distribution: task ``k`` is CoinRun level ``k``.

Each task is one Procgen level (``ProcgenGym3Env(num_levels=1, start_level=k)``). :class:`CoinRunVecEnv` steps
several levels as one SB3 :class:`~stable_baselines3.common.vec_env.VecEnv` over a single gym3 env, and
:class:`CoinRunEnv` is the one-level gymnasium form. Both give what SB3 expects of an env, which raw gym3 does not:

* a real reset: the level's first frame and state, stored when the env is built and restored with gym3's
  ``set_state`` (gym3 envs never reset on demand);
* the 1000-step time limit reported as a truncation (``info["TimeLimit.truncated"]``), with the true last frame in
  ``info["terminal_observation"]``: the time limit is enforced here instead of inside procgen, which would render the
  next episode's first frame before the last one could be seen;
* Monitor-style ``info["episode"] = {"r", "l", "t"}`` and ``info["is_success"]`` (the coin was reached) at episode
  ends, so SB3's ``rollout/ep_rew_mean`` and ``rollout/success_rate`` work.

When an episode ends inside the game (the coin, a fall into lava, a saw or an enemy), procgen resets the level
before it renders, so the frame the episode ended on does not exist. ``terminal_observation`` is then the frame the
final action was taken from, one step before the end. It is never bootstrapped from: such an episode is terminated,
not truncated, so ``(1 - done)`` removes it from a TD target.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from procgen import ProcgenGym3Env
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from sb3_metashape.tasks.base import Task, TaskSampler
from sb3_metashape.tasks.vec_env import ArrayVecEnv

__all__ = ["CoinRunLevels", "CoinRunVecEnv", "CoinRunEnv", "DISTRIBUTION_MODES", "PROCGEN_OPTIONS"]

#: the Procgen distribution modes CoinRun supports ("extreme" and "memory" are other games', "exploration" fixes the
#: level itself)
DISTRIBUTION_MODES = ("easy", "hard")
#: the visual options of ``procgen.ProcgenGym3Env`` that may be passed through ``procgen_options``
PROCGEN_OPTIONS = (
    "center_agent",
    "use_backgrounds",
    "use_monochrome_assets",
    "restrict_themes",
    "use_generated_assets",
    "paint_vel_info",
)
#: level seeds are int32 and procgen needs ``start_level + 1`` to fit, so levels are ``0 .. 2**31 - 2``
NUM_LEVELS = 2**31 - 1

_PROCGEN_TIMEOUT = 1000  # procgen's own episode limit (``Game::timeout``)
_NO_TIMEOUT = 2**31 - 1


def _spaces() -> tuple[spaces.Box, spaces.Discrete]:
    """New observation and action spaces (new objects, since spaces carry a random generator)."""
    return spaces.Box(0, 255, (64, 64, 3), np.uint8), spaces.Discrete(15)


def _check_options(distribution_mode: str, max_episode_steps: int, procgen_options: dict[str, bool]) -> None:
    if distribution_mode not in DISTRIBUTION_MODES:
        raise ValueError(f"distribution_mode must be one of {DISTRIBUTION_MODES} for CoinRun, "
                         f"got {distribution_mode!r}")
    if max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
    unknown = sorted(set(procgen_options) - set(PROCGEN_OPTIONS))
    if unknown:
        raise ValueError(f"procgen_options may only set {PROCGEN_OPTIONS}, got {unknown}")


def _make_gym3(num: int, level: int, distribution_mode: str, num_threads: int,
               procgen_options: dict[str, bool]) -> ProcgenGym3Env:
    return ProcgenGym3Env(num=num, env_name="coinrun", num_levels=1, start_level=level,
                          distribution_mode=distribution_mode, num_threads=num_threads, rand_seed=0,
                          **procgen_options)


def _without_timeout(state: bytes, level: int) -> bytes:
    """``state`` with procgen's 1000-step timeout switched off, so that the episode limit can be enforced outside.

    ``Game::serialize`` writes ``timeout`` as an int32 directly before ``current_level_seed``; that pair occurs once.
    """
    marker = struct.pack("<ii", _PROCGEN_TIMEOUT, level)
    if state.count(marker) != 1:
        raise RuntimeError(f"cannot locate the timeout in the procgen state of level {level}: "
                           f"this procgen's state format is not the one sb3_metashape supports")
    i = state.index(marker)
    return state[:i] + struct.pack("<i", _NO_TIMEOUT) + state[i + 4:]


def _level_start(level: int, distribution_mode: str, procgen_options: dict[str, bool]) -> tuple[bytes, np.ndarray]:
    """The start of ``level``: its gym3 state (timeout switched off) and its first frame."""
    env = _make_gym3(1, level, distribution_mode, 0, procgen_options)
    state = env.get_state()[0]
    _, ob, _ = env.observe()
    env.close()
    return _without_timeout(state, level), ob["rgb"][0]


class CoinRunVecEnv(ArrayVecEnv):
    """SB3 VecEnv over CoinRun levels: env ``i`` always plays ``levels[i]``.

    All levels run in one ``ProcgenGym3Env`` whose sub-env ``i`` is pinned to ``levels[i]`` by ``set_state`` with
    that level's start (a procgen state carries the level range its resets draw from). It follows the conventions of
    :class:`~sb3_metashape.tasks.vec_env.ArrayVecEnv`, with ``infos[i]["terminal_observation"]`` as described in
    :mod:`sb3_metashape.tasks.coinrun`, and adds ``infos[i]["is_success"]`` (the coin was reached) at episode ends.
    Levels are deterministic, so seeds have no effect.

    :param levels: the level of each env (level seeds, ``0 <= level < 2**31 - 1``)
    :param distribution_mode: Procgen distribution mode, ``"easy"`` or ``"hard"``
    :param max_episode_steps: steps after which an episode is truncated (procgen's limit is 1000)
    :param num_threads: gym3 worker threads stepping the levels (0: step them in the calling thread)
    :param monitor: add ``info["episode"] = {"r", "l", "t"}`` at episode ends, as SB3's ``Monitor`` does
    :param procgen_options: visual options of ``ProcgenGym3Env`` (names in :data:`PROCGEN_OPTIONS`)
    """

    def __init__(self, levels: Sequence[int], distribution_mode: str = "easy", max_episode_steps: int = 1000,
                 num_threads: int = 0, monitor: bool = True, procgen_options: dict[str, bool] | None = None) -> None:
        procgen_options = dict(procgen_options or {})
        _check_options(distribution_mode, max_episode_steps, procgen_options)
        if len(levels) == 0:
            raise ValueError("CoinRunVecEnv needs at least one level")
        self.levels = [int(k) for k in levels]
        if min(self.levels) < 0 or max(self.levels) >= NUM_LEVELS:
            raise ValueError(f"levels must lie in [0, {NUM_LEVELS}), got {self.levels}")
        self.distribution_mode = distribution_mode
        starts = [_level_start(k, distribution_mode, procgen_options) for k in self.levels]
        self._start_states = [state for state, _ in starts]
        self._first_frames = np.stack([frame for _, frame in starts])
        self._frames = self._first_frames.copy()
        self._gym3 = _make_gym3(len(self.levels), self.levels[0], distribution_mode, num_threads, procgen_options)
        super().__init__(len(self.levels), *_spaces(), max_episode_steps, monitor)
        self._reset_envs(np.arange(self.num_envs))

    def _reset_envs(self, indices: np.ndarray) -> None:
        for i in indices:
            state = self._start_states[i]
            self._gym3.call_c_func("set_state", int(i), state, len(state))
        self._frames[indices] = self._first_frames[indices]

    def _advance(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._gym3.act(actions.reshape(self.num_envs))
        rewards, ob, first = self._gym3.observe()
        frames = ob["rgb"]
        # an episode that ended in the game was reset by procgen before rendering: its last frame does not exist
        frames[first] = self._frames[first]
        self._frames = frames
        return rewards, first

    def _observe(self) -> np.ndarray:
        return self._frames.copy()

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = super().step_wait()
        for i in np.flatnonzero(dones):
            infos[i]["is_success"] = bool(rewards[i] > 0)  # only the coin gives reward, and it ends the episode
        return obs, rewards, dones, infos

    def close(self) -> None:
        self._gym3.close()


class CoinRunEnv(gym.Env[np.ndarray, np.int64]):
    """One CoinRun level as a gymnasium env (a one-level :class:`CoinRunVecEnv` underneath).

    :meth:`reset` restores the level's first frame. At the end of an episode :meth:`step` returns the frame
    described in :mod:`sb3_metashape.tasks.coinrun` and ``info["is_success"]``.

    :param level: the level seed (``0 <= level < 2**31 - 1``)
    :param distribution_mode: Procgen distribution mode, ``"easy"`` or ``"hard"``
    :param max_episode_steps: steps after which an episode is truncated (procgen's limit is 1000)
    :param procgen_options: visual options of ``ProcgenGym3Env`` (names in :data:`PROCGEN_OPTIONS`)
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, level: int, distribution_mode: str = "easy", max_episode_steps: int = 1000,
                 procgen_options: dict[str, bool] | None = None) -> None:
        self._vec = CoinRunVecEnv([level], distribution_mode, max_episode_steps, num_threads=0, monitor=False,
                                  procgen_options=procgen_options)
        self.level = self._vec.levels[0]
        self.observation_space, self.action_space = _spaces()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self._vec.reset()[0], {}

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, rewards, dones, infos = self._vec.step(np.array([action]))
        if not dones[0]:
            return obs[0], float(rewards[0]), False, False, {}
        info = infos[0]
        truncated = info["TimeLimit.truncated"]
        return (info["terminal_observation"], float(rewards[0]), not truncated, truncated,
                {"is_success": info["is_success"]})

    def close(self) -> None:
        self._vec.close()


class CoinRunLevels(TaskSampler):
    """Procgen CoinRun levels: task ``k`` is level ``k`` (``ProcgenGym3Env(num_levels=1, start_level=k)``).

    There are ``2**31 - 1`` levels; :meth:`split` gives disjoint level sets (the paper meta-trains on 2000 levels and
    meta-tests on 1000 held-out ones: ``CoinRunLevels().split(2000, 1000, seed)``). Observations are
    ``Box(0, 255, (64, 64, 3), uint8)`` frames, actions ``Discrete(15)``, and the reward is 10 on the coin, which
    ends the episode; so do lava, saws and (in ``"hard"`` mode) enemies. SB3's ``CnnPolicy`` (NatureCNN) works on
    the frames as they are, so :attr:`policy_kwargs` is empty.

    :meth:`make_vec_env` is the fast path (one :class:`CoinRunVecEnv` for all tasks); :meth:`make_env` gives a
    :class:`CoinRunEnv`.

    :param distribution_mode: Procgen distribution mode, ``"easy"`` or ``"hard"``
    :param max_episode_steps: steps after which an episode is truncated (procgen's limit is 1000)
    :param num_threads: gym3 worker threads of each VecEnv (0: step the levels in the calling thread)
    :param procgen_options: visual options of ``ProcgenGym3Env`` (names in :data:`PROCGEN_OPTIONS`)
    :param gamma: discount factor
    """

    policy_kwargs: dict[str, Any] = {}

    def __init__(self, distribution_mode: str = "easy", max_episode_steps: int = 1000, num_threads: int = 0,
                 procgen_options: dict[str, bool] | None = None, gamma: float = 0.99) -> None:
        procgen_options = dict(procgen_options or {})
        _check_options(distribution_mode, max_episode_steps, procgen_options)
        super().__init__(f"coinrun-{distribution_mode}", gamma)
        self.distribution_mode = distribution_mode
        self.max_episode_steps = int(max_episode_steps)
        self.num_threads = int(num_threads)
        self.procgen_options = procgen_options
        self._spaces = _spaces()

    def _params(self, index: int) -> dict[str, Any]:
        return {"level": index}

    def _num_tasks(self) -> int:
        return NUM_LEVELS

    @property
    def observation_space(self) -> spaces.Box:
        return self._spaces[0]

    @property
    def action_space(self) -> spaces.Discrete:
        return self._spaces[1]

    def make_env(self, task: Task) -> CoinRunEnv:
        return CoinRunEnv(task.index, self.distribution_mode, self.max_episode_steps, self.procgen_options)

    def make_vec_env(self, tasks: Sequence[Task], monitor: bool = True) -> CoinRunVecEnv:
        """One :class:`CoinRunVecEnv` with env ``i`` playing ``tasks[i]``'s level.

        :param tasks: the tasks (levels)
        :param monitor: add Monitor-style ``info["episode"]`` at episode ends
        """
        return CoinRunVecEnv([t.index for t in tasks], self.distribution_mode, self.max_episode_steps,
                             self.num_threads, monitor, self.procgen_options)
