"""Overhead of potential-based shaping on stock SB3 DQN: the wrapper's own CPU time per step, and the wall ratio.

Runs ``DQN.learn`` without and with :class:`~sb3_metashape.PotentialShapingWrapper` (same seed, same steps, default
DQN hyper-parameters) on

* ``mlp``: CartPole-v1 with ``MlpPolicy``, shaped by an MLP MD3QN prior (``RandomNetworkPotential``: the
  architecture ``MetaDQN("MlpPolicy", ...)`` exports);
* ``cnn``: a synthetic 64x64x3 uint8 image env with ``CnnPolicy``, shaped by a NatureCNN MD3QN prior (the CoinRun
  architecture).

The runs are interleaved (plain, shaped, plain, shaped, ...) after one untimed warm-up of each, so that load from
other processes hits both alike. Each pair gives

* **own CPU**: ``1 + wrapper / plain``, where ``wrapper`` is the thread CPU time spent in the shaping wrapper itself
  (its ``step`` and ``reset`` less those of the env it wraps: the prior call, the arithmetic, the info entry) and
  ``plain`` the thread CPU time of the plain run: what the wrapper adds to a stock DQN step, which other processes
  on the machine barely disturb. The targets apply to it: at most 1.10x (MLP) and 1.25x (CNN).
* **wall**: shaped wall time / plain wall time, which includes the indirect costs (caches) and the noise of other
  processes.

Both are printed as the median over the pairs. Torch runs on one thread. Exits with status 1 if a target is missed.

.. code-block:: bash

    OMP_NUM_THREADS=1 python benchmarks/shaping_overhead.py            # both cases, 7 pairs each
    OMP_NUM_THREADS=1 python benchmarks/shaping_overhead.py --only mlp --reps 11
    OMP_NUM_THREADS=1 python benchmarks/shaping_overhead.py --only mlp --torch-only   # without the numpy MLP path
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.monitor import Monitor

from sb3_metashape.shaping.potentials import RandomNetworkPotential
from sb3_metashape.shaping.prior import Prior
from sb3_metashape.shaping.wrappers import PotentialShapingWrapper

TARGETS = {"mlp": 1.10, "cnn": 1.25}


class SyntheticImageEnv(gym.Env):
    """A cheap 64x64x3 uint8 env: frames drawn from a fixed bank of random images, reward 1 for action 0, episodes
    of 100 steps (truncated), so that the env costs next to nothing next to the CNN.

    :param n_actions: number of discrete actions
    :param bank_size: number of distinct frames
    """

    observation_space = spaces.Box(0, 255, (64, 64, 3), np.uint8)

    def __init__(self, n_actions: int = 4, bank_size: int = 64) -> None:
        self.action_space = spaces.Discrete(n_actions)
        self._frames = np.random.default_rng(0).integers(0, 256, (bank_size, 64, 64, 3), dtype=np.uint8)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._t = 0
        return self._frame(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._t += 1
        return self._frame(), float(action == 0), False, self._t >= 100, {}

    def _frame(self) -> np.ndarray:
        return self._frames[self.np_random.integers(len(self._frames))]


class ThreadTimer(gym.Wrapper):
    """Adds the thread CPU time spent in the wrapped env's ``step`` and ``reset`` to :attr:`seconds`.

    :param env: the env to time
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.seconds = 0.0

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        start = time.thread_time()
        result = self.env.step(action)
        self.seconds += time.thread_time() - start
        return result

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        start = time.thread_time()
        result = self.env.reset(**kwargs)
        self.seconds += time.thread_time() - start
        return result


@dataclass
class Run:
    """One ``learn``: wall and thread CPU seconds, and the thread CPU seconds spent in the shaping wrapper itself
    (0 for a plain run)."""

    wall: float
    cpu: float
    wrapper: float = 0.0


@dataclass
class Summary:
    """The medians over the (plain, shaped) pairs of one case."""

    plain_us_per_step: float  #: thread CPU time of a plain step
    wrapper_us_per_step: float  #: thread CPU time spent in the shaping wrapper per step
    own_cpu_ratio: float  #: ``1 + wrapper / plain`` (CPU time)
    wall_ratio: float  #: shaped wall time / plain wall time


def summarize(plain: list[Run], shaped: list[Run], steps: int) -> Summary:
    """The medians of the per-pair figures.

    :param plain: the plain runs
    :param shaped: the shaped runs, in the same order (``shaped[i]`` ran right after ``plain[i]``)
    :param steps: DQN steps of each run
    """
    pairs = list(zip(plain, shaped))
    return Summary(
        plain_us_per_step=statistics.median(p.cpu for p in plain) / steps * 1e6,
        wrapper_us_per_step=statistics.median(s.wrapper for s in shaped) / steps * 1e6,
        own_cpu_ratio=statistics.median(1.0 + s.wrapper / p.cpu for p, s in pairs),
        wall_ratio=statistics.median(s.wall / p.wall for p, s in pairs),
    )


@dataclass
class Case:
    """One benchmark: the raw env, the prior that shapes it, the DQN and the number of steps."""

    make_env: Callable[[], gym.Env]
    make_prior: Callable[[spaces.Space], Prior]
    make_model: Callable[[gym.Env], DQN]
    steps: int

    def run(self, shaped: bool, steps: int) -> Run:
        """One ``learn(steps)`` (model construction excluded).

        :param shaped: whether the env is shaped by the prior
        :param steps: DQN steps
        """
        inner = ThreadTimer(Monitor(self.make_env()))
        env = ThreadTimer(PotentialShapingWrapper(inner, self.make_prior(inner.observation_space))) if shaped else inner
        model = self.make_model(env)
        wall, cpu = time.perf_counter(), time.thread_time()
        model.learn(steps)
        wall, cpu = time.perf_counter() - wall, time.thread_time() - cpu
        return Run(wall, cpu, env.seconds - inner.seconds if shaped else 0.0)


def _prior(space: spaces.Space, torch_only: bool, **kwargs: Any) -> Prior:
    prior = RandomNetworkPotential(space, seed=0, **kwargs)
    if torch_only:
        prior._mlp = None  # Prior.value then takes the batch path: torch
    return prior


def _cases(mlp_steps: int, cnn_steps: int, torch_only: bool = False) -> dict[str, Case]:
    return {
        "mlp": Case(lambda: gym.make("CartPole-v1"),
                    lambda space: _prior(space, torch_only),
                    lambda env: DQN("MlpPolicy", env, seed=0, device="cpu"),
                    mlp_steps),
        "cnn": Case(SyntheticImageEnv,
                    lambda space: _prior(space, torch_only, n_actions=4),
                    lambda env: DQN("CnnPolicy", env, seed=0, device="cpu", buffer_size=5_000),
                    cnn_steps),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=sorted(TARGETS), help="run one case only")
    parser.add_argument("--reps", type=int, default=7, help="timed (plain, shaped) pairs per case")
    parser.add_argument("--mlp-steps", type=int, default=4_000, help="DQN steps of the CartPole runs")
    parser.add_argument("--cnn-steps", type=int, default=500, help="DQN steps of the image runs")
    parser.add_argument("--torch-only", action="store_true",
                        help="evaluate Prior.value of the MLP prior by torch too, to see what its numpy path saves")
    args = parser.parse_args()
    th.set_num_threads(1)
    failed = False
    print("| case | DQN steps | pairs | plain step (CPU) | wrapper (CPU) | own CPU | wall | target | |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, case in _cases(args.mlp_steps, args.cnn_steps, args.torch_only).items():
        if args.only not in (None, name):
            continue
        case.run(False, case.steps // 5)  # warm-up: imports, allocator, oneDNN primitives
        case.run(True, case.steps // 5)
        plain, shaped = [], []
        for _ in range(args.reps):
            plain.append(case.run(False, case.steps))
            shaped.append(case.run(True, case.steps))
        result = summarize(plain, shaped, case.steps)
        ok = result.own_cpu_ratio <= TARGETS[name]
        failed |= not ok
        print(f"| {name} | {case.steps} | {args.reps} | {result.plain_us_per_step:.0f} us | "
              f"{result.wrapper_us_per_step:.0f} us | {result.own_cpu_ratio:.3f}x | {result.wall_ratio:.3f}x | "
              f"<= {TARGETS[name]:.2f}x | {'ok' if ok else 'MISSED'} |", flush=True)
    raise SystemExit(1 if failed else 0)


if __name__ == "__main__":
    main()
