"""CartPoles: CartPole-v1 tasks that differ in the length of the pole (paper section 5.1).

The pole length is the FULL length of the pole, in metres: gymnasium's ``CartPoleEnv.length`` is half of it (the
distance from the pivot to the pole's centre of mass), so a task with ``pole_length=L`` has ``env.length == L / 2``
and ``env.polemass_length == masspole * L / 2``. Stock CartPole-v1 is ``pole_length=1.0``.

:class:`CartPoles` has gymnasium's two discrete actions; :class:`ContinuousCartPoles` holds the same tasks with one
continuous action in ``[-1, 1]`` that scales the force (for DDPG). Both step many tasks at once as numpy arrays in
:class:`CartPolesVecEnv`, with the same trajectories as the gymnasium envs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.wrappers import TimeLimit

from sb3_metashape.tasks.base import Task, TaskSampler
from sb3_metashape.tasks.vec_env import ArrayVecEnv

__all__ = ["CartPoles", "ContinuousCartPoles", "PoleLengthCartPoleEnv", "ContinuousCartPoleEnv", "CartPolesVecEnv"]

# CartPoleEnv's constants (gymnasium sets them in __init__; the pole length is the only one a task changes)
GRAVITY = 9.8
MASSCART = 1.0
MASSPOLE = 0.1
TOTAL_MASS = MASSCART + MASSPOLE
FORCE_MAG = 10.0
TAU = 0.02
THETA_THRESHOLD = 12 * 2 * np.pi / 360
X_THRESHOLD = 2.4


def cartpole_dynamics(state: np.ndarray, force: np.ndarray | float, length: np.ndarray | float) -> np.ndarray:
    """One Euler step of CartPole-v1, written as gymnasium writes it, for one state or a batch.

    :param state: ``(x, x_dot, theta, theta_dot)`` along the last axis, float64
    :param force: force on the cart (one per state)
    :param length: HALF pole length (gymnasium's ``length``; one per state)
    :return: the next state, same shape as ``state``
    """
    x, x_dot, theta, theta_dot = np.moveaxis(state, -1, 0)
    polemass_length = MASSPOLE * length
    costheta = np.cos(theta)
    sintheta = np.sin(theta)
    temp = (force + polemass_length * np.square(theta_dot) * sintheta) / TOTAL_MASS
    thetaacc = (GRAVITY * sintheta - costheta * temp) / (
        length * (4.0 / 3.0 - MASSPOLE * np.square(costheta) / TOTAL_MASS)
    )
    xacc = temp - polemass_length * thetaacc * costheta / TOTAL_MASS
    return np.stack(
        (x + TAU * x_dot, x_dot + TAU * xacc, theta + TAU * theta_dot, theta_dot + TAU * thetaacc), axis=-1
    )


def cartpole_failed(state: np.ndarray) -> np.ndarray | bool:
    """Whether the cart left the track or the pole fell past 12 degrees (CartPole-v1's termination)."""
    x, theta = state[..., 0], state[..., 2]
    return (x < -X_THRESHOLD) | (x > X_THRESHOLD) | (theta < -THETA_THRESHOLD) | (theta > THETA_THRESHOLD)


def _check_render_mode(render_mode: str | None, allowed: Sequence[str]) -> None:
    if render_mode is not None and render_mode not in allowed:
        raise ValueError(f"render_mode must be None or one of {list(allowed)}, got {render_mode!r}")


def _check_pole_length(pole_length: float) -> None:
    if not (np.isfinite(pole_length) and pole_length > 0):
        raise ValueError(f"pole length must be a positive number, got {pole_length}")


class PoleLengthCartPoleEnv(CartPoleEnv):
    """Gymnasium's ``CartPoleEnv`` with a given pole length (no time limit: :meth:`CartPoles.make_env` adds it).

    :param pole_length: FULL pole length in metres (``self.length`` is half of it); CartPole-v1 has 1.0
    :param render_mode: ``None``, ``"human"`` or ``"rgb_array"`` (rendering needs pygame)
    """

    def __init__(self, pole_length: float, render_mode: str | None = None) -> None:
        _check_pole_length(pole_length)
        _check_render_mode(render_mode, self.metadata["render_modes"])
        super().__init__(render_mode=render_mode)
        self.pole_length = float(pole_length)
        self.length = self.pole_length / 2.0
        self.polemass_length = self.masspole * self.length


class ContinuousCartPoleEnv(PoleLengthCartPoleEnv):
    """The cart-pole with one continuous action: force ``= clip(a, -1, 1) * force_mag``.

    Actions ``+1`` and ``-1`` give exactly the trajectories of the discrete actions ``1`` and ``0``.

    :param pole_length: FULL pole length in metres
    :param render_mode: ``None``, ``"human"`` or ``"rgb_array"``
    """

    def __init__(self, pole_length: float, render_mode: str | None = None) -> None:
        super().__init__(pole_length, render_mode=render_mode)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.state is None:
            raise RuntimeError("Call reset before using step method.")
        force = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0)) * self.force_mag
        self.state = cartpole_dynamics(np.asarray(self.state, dtype=np.float64), force, self.length)
        terminated = bool(cartpole_failed(self.state))
        if self.render_mode == "human":
            self.render()
        return self.state.astype(np.float32), 1.0, terminated, False, {}


class CartPolesVecEnv(ArrayVecEnv):
    """Many cart-poles, one per pole length, stepped as one numpy array (same trajectories as the gymnasium envs).

    :param pole_lengths: FULL pole length of each env
    :param continuous: actions in ``[-1, 1]`` of shape ``(n, 1)`` (as :class:`ContinuousCartPoleEnv`) instead of 0/1
    :param max_episode_steps: time limit (CartPole-v1: 500)
    :param monitor: report finished episodes in ``info["episode"]`` as SB3's ``Monitor`` does
    """

    def __init__(
        self,
        pole_lengths: Sequence[float],
        continuous: bool = False,
        max_episode_steps: int = 500,
        monitor: bool = True,
    ) -> None:
        for length in pole_lengths:
            _check_pole_length(length)
        probe = (ContinuousCartPoleEnv if continuous else PoleLengthCartPoleEnv)(1.0)
        super().__init__(len(pole_lengths), probe.observation_space, probe.action_space, max_episode_steps, monitor)
        self.continuous = continuous
        self.pole_lengths = np.asarray(pole_lengths, dtype=np.float64)
        self.lengths = self.pole_lengths / 2.0
        self.state = np.zeros((self.num_envs, 4), dtype=np.float64)

    def _reset_envs(self, indices: np.ndarray) -> None:
        for i in indices:
            self.state[i] = self.np_randoms[i].uniform(low=-0.05, high=0.05, size=(4,))

    def _advance(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.continuous:
            force = np.clip(actions.astype(np.float64).reshape(self.num_envs), -1.0, 1.0) * FORCE_MAG
        else:
            actions = actions.reshape(self.num_envs)
            if not np.all((actions == 0) | (actions == 1)):
                raise ValueError(f"discrete cart-pole actions must be 0 or 1, got {actions}")
            force = np.where(actions == 1, FORCE_MAG, -FORCE_MAG)
        self.state = cartpole_dynamics(self.state, force, self.lengths)
        return np.ones(self.num_envs), cartpole_failed(self.state)

    def _observe(self) -> np.ndarray:
        return self.state.astype(np.float32)


class CartPoles(TaskSampler):
    """CartPole-v1 tasks whose FULL pole length is drawn uniformly from ``pole_length_range`` (paper: [0.25, 5]).

    Task ``k`` has pole length ``default_rng(k).uniform(low, high)``.

    :param pole_length_range: ``(low, high)`` of the FULL pole length in metres, ``0 < low <= high``
        (gymnasium's ``length`` attribute is half of it; stock CartPole-v1 is 1.0)
    :param max_episode_steps: time limit of an episode (CartPole-v1: 500)
    :param gamma: discount factor
    :param name: short name used in task ids
    """

    #: the paper's mD3QN: an MLP with two hidden layers of 32 units before the value heads
    policy_kwargs: dict[str, Any] = {"net_arch": [32, 32]}
    #: whether the tasks take one continuous action in [-1, 1] instead of two discrete ones
    continuous: bool = False

    def __init__(
        self,
        pole_length_range: tuple[float, float] = (0.25, 5.0),
        max_episode_steps: int = 500,
        gamma: float = 0.99,
        name: str = "cartpoles",
    ) -> None:
        super().__init__(name, gamma)
        if len(pole_length_range) != 2:
            raise ValueError(f"pole_length_range must be (low, high), got {pole_length_range}")
        low, high = (float(v) for v in pole_length_range)
        if not (np.isfinite(low) and np.isfinite(high) and 0.0 < low <= high):
            raise ValueError(f"pole_length_range must satisfy 0 < low <= high, got {pole_length_range}")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.pole_length_range = (low, high)
        self.max_episode_steps = int(max_episode_steps)

    def _params(self, index: int) -> dict[str, Any]:
        low, high = self.pole_length_range
        return {"pole_length": float(np.random.default_rng(index).uniform(low, high))}

    def _param_key(self, params: dict[str, Any]) -> Any:
        return params["pole_length"]

    def _max_distinct_tasks(self) -> int | None:
        low, high = self.pole_length_range
        return 1 if low == high else None

    def make_env(self, task: Task) -> gym.Env:
        """CartPole-v1 with the task's pole length, inside a ``TimeLimit`` of ``max_episode_steps``."""
        env_class = ContinuousCartPoleEnv if self.continuous else PoleLengthCartPoleEnv
        return TimeLimit(env_class(task.params["pole_length"]), max_episode_steps=self.max_episode_steps)

    def make_vec_env(self, tasks: Sequence[Task], monitor: bool = True) -> CartPolesVecEnv:
        """A :class:`CartPolesVecEnv` of ``tasks`` (env ``i`` is ``tasks[i]``)."""
        return CartPolesVecEnv(
            [t.params["pole_length"] for t in tasks], self.continuous, self.max_episode_steps, monitor
        )


class ContinuousCartPoles(CartPoles):
    """The tasks of :class:`CartPoles` (same index, same pole length) with ``Box(-1, 1, (1,))`` actions.

    The force on the cart is ``clip(a, -1, 1) * 10`` N (gymnasium has no continuous CartPole); actions of exactly
    ``+1``/``-1`` reproduce the discrete tasks.

    :param pole_length_range: ``(low, high)`` of the FULL pole length in metres
    :param max_episode_steps: time limit of an episode
    :param gamma: discount factor
    :param name: short name used in task ids
    """

    continuous = True

    def __init__(
        self,
        pole_length_range: tuple[float, float] = (0.25, 5.0),
        max_episode_steps: int = 500,
        gamma: float = 0.99,
        name: str = "cartpoles-continuous",
    ) -> None:
        super().__init__(pole_length_range, max_episode_steps, gamma, name)
