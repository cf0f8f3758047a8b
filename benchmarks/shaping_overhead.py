"""Wall-time overhead of potential-based shaping on stock SB3 DQN.

Times ``DQN.learn`` with and without :class:`~sb3_metashape.PotentialShapingWrapper` (same seed, same steps,
default DQN hyper-parameters) on

* ``mlp``: CartPole-v1 with ``MlpPolicy``, shaped by an MLP MD3QN prior (``RandomNetworkPotential``: the
  architecture ``MetaDQN("MlpPolicy", ...)`` exports, evaluated by the prior's numpy path);
* ``cnn``: a synthetic 64x64x3 uint8 image env with ``CnnPolicy``, shaped by a NatureCNN MD3QN prior (the CoinRun
  architecture, also evaluated by the numpy path).

Runs are interleaved (plain, shaped, plain, shaped, ...) after one untimed warm-up of each, so that load from other
processes hits both alike. Two ratios are printed: the median of the per-pair ratios ``shaped / plain`` and the
ratio of the fastest shaped run to the fastest plain run. The runs are deterministic (same seed, same work), and on a
shared machine other processes only ever add time (identical runs here spread by 25%, in CPU time too), so the
fastest run of each kind is the least disturbed one and their ratio is the steadier estimate, as ``timeit``
recommends for timings. The targets, at most 1.05x (MLP) and 1.10x (CNN), are checked on that wall-time ratio; the
process CPU-time ratios are printed too.

On a busy machine single runs vary by +-15%, more than the effect measured. One more, instrumented shaped run
therefore measures the thread CPU time spent in the shaping wrapper itself (its ``step``/``reset`` less the env it
wraps) and prints ``total / (total - shaping)``: the overhead with the noise of other processes left out (but also
without the indirect cost of the prior's weights in the caches). Torch runs on one thread. Exits with status 1 if a
wall-time target is missed.

.. code-block:: bash

    OMP_NUM_THREADS=1 python benchmarks/shaping_overhead.py            # both cases, 7 pairs each
    OMP_NUM_THREADS=1 python benchmarks/shaping_overhead.py --only mlp --reps 11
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
class Case:
    """One benchmark: the raw env, the prior that shapes it, the DQN and the number of steps."""

    make_env: Callable[[], gym.Env]
    make_prior: Callable[[spaces.Space], Prior]
    make_model: Callable[[gym.Env], DQN]
    steps: int

    def run(self, shaped: bool, steps: int) -> tuple[float, float]:
        """Wall and process CPU seconds of ``learn(steps)`` (model construction excluded).

        :param shaped: whether the env is shaped by the prior
        :param steps: DQN steps
        """
        env = self.make_env()
        if shaped:
            env = PotentialShapingWrapper(env, self.make_prior(env.observation_space))
        model = self.make_model(env)
        wall, cpu = time.perf_counter(), time.process_time()
        model.learn(steps)
        return time.perf_counter() - wall, time.process_time() - cpu

    def prior_call_seconds(self, calls: int = 500) -> float:
        """Median seconds of one call of the prior on one observation (the shaping's own work per step), on a
        warm cache; inside DQN the caches are colder."""
        env = self.make_env()
        prior = self.make_prior(env.observation_space)
        observation = env.reset(seed=0)[0]
        times = []
        for _ in range(calls):
            start = time.perf_counter()
            prior.value(observation)  # what PotentialShapingWrapper calls
            times.append(time.perf_counter() - start)
        return statistics.median(times[calls // 10:])

    def shaping_share(self) -> tuple[float, float]:
        """Thread CPU seconds of one shaped ``learn(steps)`` and the part spent in the shaping wrapper itself."""
        inner = ThreadTimer(Monitor(self.make_env()))
        outer = ThreadTimer(PotentialShapingWrapper(inner, self.make_prior(inner.observation_space)))
        model = self.make_model(outer)
        start = time.thread_time()
        model.learn(self.steps)
        return time.thread_time() - start, outer.seconds - inner.seconds


def _cases(mlp_steps: int, cnn_steps: int) -> dict[str, Case]:
    return {
        "mlp": Case(lambda: gym.make("CartPole-v1"),
                    lambda space: RandomNetworkPotential(space, seed=0),
                    lambda env: DQN("MlpPolicy", env, seed=0, device="cpu"),
                    mlp_steps),
        "cnn": Case(SyntheticImageEnv,
                    lambda space: RandomNetworkPotential(space, seed=0, n_actions=4),
                    lambda env: DQN("CnnPolicy", env, seed=0, device="cpu", buffer_size=5_000),
                    cnn_steps),
    }


def _report(label: str, plain: list[float], shaped: list[float]) -> float:
    """Print the times of one measure, the median per-pair ratio and the ratio of the fastest runs; return the
    latter."""
    ratios = [s / p for p, s in zip(plain, shaped)]
    fastest = min(shaped) / min(plain)
    print(f"  {label}: plain {' '.join(f'{t:.2f}' for t in plain)} | shaped {' '.join(f'{t:.2f}' for t in shaped)}")
    print(f"        pair ratios {' '.join(f'{r:.3f}' for r in ratios)} | median {statistics.median(ratios):.3f}x"
          f" | fastest shaped / fastest plain {fastest:.3f}x")
    return fastest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=sorted(TARGETS), help="run one case only")
    parser.add_argument("--reps", type=int, default=7, help="timed (plain, shaped) pairs per case")
    parser.add_argument("--mlp-steps", type=int, default=4_000, help="DQN steps of the CartPole runs")
    parser.add_argument("--cnn-steps", type=int, default=500, help="DQN steps of the image runs")
    args = parser.parse_args()
    th.set_num_threads(1)
    failed = False
    for name, case in _cases(args.mlp_steps, args.cnn_steps).items():
        if args.only not in (None, name):
            continue
        case.run(False, case.steps // 5)  # warm-up: imports, allocator, oneDNN primitives
        case.run(True, case.steps // 5)
        plain, shaped = [], []
        for _ in range(args.reps):
            plain.append(case.run(False, case.steps))
            shaped.append(case.run(True, case.steps))
        print(f"{name}: {case.steps} DQN steps, {args.reps} interleaved (plain, shaped) pairs, seconds")
        ratio = _report("wall", [t[0] for t in plain], [t[0] for t in shaped])
        _report("cpu ", [t[1] for t in plain], [t[1] for t in shaped])
        print(f"  one prior call on one observation (warm cache): {case.prior_call_seconds() * 1e6:.0f} us")
        total, shaping = case.shaping_share()
        print(f"  shaping wrapper's own CPU time: {shaping / case.steps * 1e6:.0f} us/step, "
              f"{shaping / total:.1%} of a shaped run: overhead without others' noise {total / (total - shaping):.3f}x")
        ok = ratio <= TARGETS[name]
        failed |= not ok
        print(f"  => wall-time overhead (fastest runs) {ratio:.3f}x, target <= {TARGETS[name]:.2f}x: "
              f"{'ok' if ok else 'MISSED'}")
    raise SystemExit(1 if failed else 0)


if __name__ == "__main__":
    main()
