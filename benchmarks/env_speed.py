"""Environment steps per second of the task distributions: single envs, SB3's DummyVecEnv and the array VecEnvs.

Run: ``OMP_NUM_THREADS=1 python benchmarks/env_speed.py`` (``--steps`` per measurement, ``--repeats``; the best
repeat is reported, which is the least disturbed by other processes on a shared machine). A VecEnv step of ``n``
envs counts as ``n`` env steps. Random actions are drawn before timing.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from sb3_metashape.tasks import CartPoles, GridMazes, TaskSampler  # noqa: E402


def best_rate(run: Callable[[], int], repeats: int) -> float:
    """Highest ``steps / seconds`` over ``repeats`` calls of ``run`` (which returns the steps it took)."""
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        steps = run()
        rates.append(steps / (time.perf_counter() - start))
    return max(rates)


def single_env_rate(dist: TaskSampler, steps: int, repeats: int) -> float:
    env = dist.task(0).make_env()
    actions = [env.action_space.sample() for _ in range(steps)]

    def run() -> int:
        env.reset(seed=0)
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        return steps

    return best_rate(run, repeats)


def vec_env_rate(dist: TaskSampler, n_envs: int, fast: bool, steps: int, repeats: int) -> float:
    tasks = dist.sample(n_envs, seed=0)
    venv = dist.make_vec_env(tasks) if fast else TaskSampler.make_vec_env(dist, tasks)
    n_steps = max(1, steps // n_envs)
    actions = [np.array([venv.action_space.sample() for _ in range(n_envs)]) for _ in range(n_steps)]

    def run() -> int:
        venv.seed(0)
        venv.reset()
        for action in actions:
            venv.step(action)
        return n_steps * n_envs

    return best_rate(run, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50_000, help="env steps per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)

    print("| domain | env | envs | steps/s |")
    print("|---|---|---:|---:|")
    for name, dist in [("CartPoles", CartPoles()), ("GridMazes 8x8", GridMazes())]:
        rows = [("gymnasium env (single)", 1, single_env_rate(dist, args.steps, args.repeats))]
        for n_envs in (10, 100):
            for env_name, fast in (("DummyVecEnv + Monitor", False), ("array VecEnv (make_vec_env)", True)):
                rows.append((env_name, n_envs, vec_env_rate(dist, n_envs, fast, args.steps, args.repeats)))
        for env_name, n_envs, rate in rows:
            print(f"| {name} | {env_name} | {n_envs} | {rate:,.0f} |")


if __name__ == "__main__":
    main()
