"""Wall-time overhead of potential-based shaping on stock SB3 DQN.

Times ``DQN.learn`` with and without :class:`~sb3_metashape.PotentialShapingWrapper` (same seed, same steps) on

* CartPole-v1 with ``MlpPolicy``, shaped by an MLP MD3QN prior (``RandomNetworkPotential``: the architecture
  ``MetaDQN("MlpPolicy", ...)`` exports);
* a synthetic 64x64x3 uint8 image env with ``CnnPolicy``, shaped by a NatureCNN MD3QN prior (the CoinRun
  architecture).

Runs are interleaved (plain, shaped, plain, shaped, ...) after one untimed warm-up of each, and the median of the
per-pair ratios ``shaped / plain`` is reported, so that load from other processes on the machine hits both alike.
The targets, at most 1.05x (MLP) and 1.10x (CNN), apply to wall time; the ratio of process CPU times is printed
too, as it is far less sensitive to other processes on a shared machine. Torch runs on one thread.

.. code-block:: bash

    OMP_NUM_THREADS=1 python benchmarks/shaping_overhead.py            # both, 5 pairs each
    OMP_NUM_THREADS=1 python benchmarks/shaping_overhead.py --only mlp --reps 9
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN

from sb3_metashape.potentials import RandomNetworkPotential
from sb3_metashape.shaping import PotentialShapingWrapper

TARGETS = {"mlp": 1.05, "cnn": 1.10}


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


def _cases(mlp_steps: int, cnn_steps: int) -> dict[str, tuple[Callable[[bool], DQN], int]]:
    def mlp(shaped: bool) -> DQN:
        env = gym.make("CartPole-v1")
        if shaped:
            env = PotentialShapingWrapper(env, RandomNetworkPotential(env.observation_space, seed=0))
        return DQN("MlpPolicy", env, seed=0, device="cpu")

    def cnn(shaped: bool) -> DQN:
        env: gym.Env = SyntheticImageEnv()
        if shaped:
            env = PotentialShapingWrapper(env, RandomNetworkPotential(env.observation_space, seed=0, n_actions=4))
        return DQN("CnnPolicy", env, seed=0, device="cpu", buffer_size=5_000, learning_starts=100)

    return {"mlp": (mlp, mlp_steps), "cnn": (cnn, cnn_steps)}


def _time(make: Callable[[bool], DQN], shaped: bool, steps: int) -> tuple[float, float]:
    """Wall and process CPU seconds of ``make(shaped).learn(steps)`` (model construction excluded)."""
    model = make(shaped)
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(steps)
    return time.perf_counter() - wall, time.process_time() - cpu


def _report(label: str, plain: list[float], shaped: list[float]) -> float:
    """Print the times of one measure and return the median per-pair ratio."""
    ratios = [s / p for p, s in zip(plain, shaped)]
    print(f"  {label}: plain {' '.join(f'{t:.2f}' for t in plain)} | shaped {' '.join(f'{t:.2f}' for t in shaped)} "
          f"| ratios {' '.join(f'{r:.3f}' for r in ratios)} | median ratio {statistics.median(ratios):.3f}x")
    return statistics.median(ratios)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=sorted(TARGETS), help="run one case only")
    parser.add_argument("--reps", type=int, default=5, help="timed (plain, shaped) pairs per case")
    parser.add_argument("--mlp-steps", type=int, default=5_000, help="DQN steps of the CartPole runs")
    parser.add_argument("--cnn-steps", type=int, default=600, help="DQN steps of the image runs")
    args = parser.parse_args()
    th.set_num_threads(1)
    failed = False
    for name, (make, steps) in _cases(args.mlp_steps, args.cnn_steps).items():
        if args.only not in (None, name):
            continue
        _time(make, False, steps // 5)  # warm-up: imports, allocator, oneDNN primitives
        _time(make, True, steps // 5)
        plain, shaped = [], []
        for _ in range(args.reps):
            plain.append(_time(make, False, steps))
            shaped.append(_time(make, True, steps))
        print(f"{name}: {steps} DQN steps, {args.reps} interleaved (plain, shaped) pairs, seconds")
        ratio = _report("wall", [t[0] for t in plain], [t[0] for t in shaped])
        _report("cpu ", [t[1] for t in plain], [t[1] for t in shaped])
        ok = ratio <= TARGETS[name]
        failed |= not ok
        print(f"  => wall-time overhead {ratio:.3f}x, target <= {TARGETS[name]:.2f}x: {'ok' if ok else 'MISSED'}")
    raise SystemExit(1 if failed else 0)


if __name__ == "__main__":
    main()
