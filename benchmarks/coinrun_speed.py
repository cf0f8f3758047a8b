"""Steps per second of CoinRun: raw procgen gym3 against the SB3 VecEnv of ``CoinRunLevels``.

Every configuration steps random actions (drawn before timing) and reports env steps per second (one step of an
n-env VecEnv counts n) by wall clock and by process CPU time, each the median of ``--repeats`` runs. The
configurations take turns run by run, so that load from other processes spreads over all of them::

    OMP_NUM_THREADS=1 python benchmarks/coinrun_speed.py [--steps 10000] [--repeats 5] [--num-threads 0]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
from procgen import ProcgenGym3Env

from sb3_metashape.tasks.coinrun import CoinRunEnv, CoinRunVecEnv


Speed = tuple[float, float]  # env steps per second by wall clock and by CPU time


def _timed(step: Callable[[np.ndarray], object], actions: np.ndarray) -> Speed:
    """Env steps per second of ``step`` over the rows of ``actions``."""
    wall, cpu = time.perf_counter(), time.process_time()
    for row in actions:
        step(row)
    return actions.size / (time.perf_counter() - wall), actions.size / (time.process_time() - cpu)


def raw_gym3(n: int, actions: np.ndarray, num_threads: int) -> Speed:
    """One ``ProcgenGym3Env`` with ``n`` sub-envs (levels not pinned: the baseline)."""
    env = ProcgenGym3Env(num=n, env_name="coinrun", distribution_mode="easy", num_levels=1, start_level=0,
                         num_threads=num_threads)

    def step(row: np.ndarray) -> None:
        env.act(row)
        env.observe()

    speed = _timed(step, actions.astype(np.int32))
    env.close()
    return speed


def raw_gym3_list(n: int, actions: np.ndarray, num_threads: int) -> Speed:
    """``n`` one-level ``ProcgenGym3Env`` objects stepped one after another (the alternative to pinning)."""
    envs = [ProcgenGym3Env(num=1, env_name="coinrun", distribution_mode="easy", num_levels=1, start_level=k,
                           num_threads=num_threads) for k in range(n)]

    def step(row: np.ndarray) -> None:
        for env, action in zip(envs, row):
            env.act(action[None])
        for env in envs:
            env.observe()

    speed = _timed(step, actions.astype(np.int32))
    for env in envs:
        env.close()
    return speed


def vec_env(n: int, actions: np.ndarray, num_threads: int) -> Speed:
    """``CoinRunVecEnv`` over levels ``0 .. n-1`` (what ``CoinRunLevels.make_vec_env`` builds)."""
    env = CoinRunVecEnv(list(range(n)), num_threads=num_threads)
    env.reset()
    speed = _timed(env.step, actions)
    env.close()
    return speed


def gymnasium_env(n: int, actions: np.ndarray, num_threads: int) -> Speed:
    """``CoinRunEnv`` (what ``CoinRunLevels.make_env`` builds), reset at episode ends; always one env, no threads."""
    env = CoinRunEnv(0)
    env.reset()

    def step(row: np.ndarray) -> None:
        _, _, terminated, truncated, _ = env.step(row[0])
        if terminated or truncated:
            env.reset()

    speed = _timed(step, actions)
    env.close()
    return speed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10000, help="env steps per run")
    parser.add_argument("--repeats", type=int, default=5, help="runs per configuration (the median is reported)")
    parser.add_argument("--num-threads", type=int, default=0, help="gym3 worker threads (0: the calling thread)")
    args = parser.parse_args()

    configs: list[tuple[str, int, Callable[[int, np.ndarray, int], Speed]]] = [
        ("raw gym3, 1 env", 1, raw_gym3),
        ("CoinRunEnv (gymnasium)", 1, gymnasium_env),
        ("CoinRunVecEnv, 1 env", 1, vec_env),
        ("raw gym3, 16 envs", 16, raw_gym3),
        ("raw gym3, 16 one-level envs", 16, raw_gym3_list),
        ("CoinRunVecEnv, 16 envs", 16, vec_env),
    ]
    CoinRunVecEnv([0]).close()  # load procgen's assets before timing
    rng = np.random.default_rng(0)
    actions = {n: rng.integers(15, size=(args.steps // n, n)) for n in {n for _, n, _ in configs}}
    speeds: list[list[Speed]] = [[] for _ in configs]
    for _ in range(args.repeats):
        for runs, (_, n, bench) in zip(speeds, configs):
            runs.append(bench(n, actions[n], args.num_threads))
    print(f"steps/s, median of {args.repeats} runs of {args.steps} env steps, num_threads={args.num_threads}")
    print(f"{'':30s} {'wall':>9s} {'CPU':>9s}")
    for (label, _, _), runs in zip(configs, speeds):
        wall = statistics.median(w for w, _ in runs)
        cpu = statistics.median(c for _, c in runs)
        print(f"{label:30s} {wall:9,.0f} {cpu:9,.0f}")


if __name__ == "__main__":
    main()
