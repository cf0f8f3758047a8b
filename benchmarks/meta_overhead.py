"""Wall time of MetaDQN against the naive-averaging baseline with the same env interactions, updates and batch
sizes, on CartPoles and GridMazes, in one run.

    python benchmarks/meta_overhead.py                 # both domains, default settings
    python benchmarks/meta_overhead.py --domain cartpoles --timesteps 50000 --repeats 3
    python benchmarks/meta_overhead.py --first-order      # first-order MAML (the default is second order)
    python benchmarks/meta_overhead.py --meta-gradient batched   # another form of the meta-gradient than "auto"

Prints, per domain, each method's median wall time, env steps/s and updates/s, and the ratio MetaDQN / naive
averaging two ways: the median of the ratios of interleaved pairs (so that background load hits both alike) and the
ratio of each method's fastest run (the least disturbed: other processes only add time to these deterministic runs).
"""

from __future__ import annotations

import argparse
import statistics
import time

from sb3_metashape import MetaDQN, NaiveAveragingDQN
from sb3_metashape.meta_dqn import META_LOSSES
from sb3_metashape.multitask_dqn import MultiTaskDQN
from sb3_metashape.tasks import CartPoles, GridMazes, TaskSampler
from sb3_metashape.threads import set_torch_threads

DOMAINS: dict[str, tuple[type[TaskSampler], str]] = {"cartpoles": (CartPoles, "MlpPolicy"),
                                                     "mazes": (GridMazes, "CnnPolicy")}


def timed_run(cls: type[MultiTaskDQN], policy: str, train: TaskSampler, timesteps: int,
              settings: dict, meta_settings: dict) -> tuple[float, int, int]:
    model = cls(policy, train, seed=0, device="cpu", **settings, **(meta_settings if cls is MetaDQN else {}))
    start = time.perf_counter()
    model.learn(timesteps)
    return time.perf_counter() - start, model.num_timesteps, model._n_updates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--domain", choices=[*DOMAINS, "all"], default="all")
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--meta-batch-size", type=int, default=10)
    parser.add_argument("--steps-per-task", type=int, default=50)
    parser.add_argument("--gradient-steps", type=int, default=10)
    parser.add_argument("--first-order", action="store_true", help="first-order MAML for MetaDQN")
    parser.add_argument("--meta-gradient", choices=["auto", *META_LOSSES], default="auto",
                        help="MetaDQN's form of the meta-gradient")
    args = parser.parse_args()
    set_torch_threads()
    settings = dict(meta_batch_size=args.meta_batch_size, steps_per_task=args.steps_per_task,
                    gradient_steps=args.gradient_steps, batch_size=32)
    meta_settings = dict(first_order=args.first_order, meta_gradient=args.meta_gradient)
    print(f"settings: {settings}, MetaDQN {meta_settings}, {args.timesteps} env steps, {args.repeats} interleaved "
          "repeats")
    for name in DOMAINS if args.domain == "all" else [args.domain]:
        distribution, policy = DOMAINS[name]
        train, _ = distribution().split(100, 1, seed=0)
        times: dict[str, list[float]] = {"MetaDQN": [], "NaiveAveragingDQN": []}
        counts = {}
        for _ in range(args.repeats):
            for cls in (MetaDQN, NaiveAveragingDQN):
                wall, steps, updates = timed_run(cls, policy, train, args.timesteps, settings, meta_settings)
                times[cls.__name__].append(wall)
                counts[cls.__name__] = (steps, updates)
        assert counts["MetaDQN"] == counts["NaiveAveragingDQN"], counts
        steps, updates = counts["MetaDQN"]
        for method, walls in times.items():
            wall = statistics.median(walls)
            print(f"{name:<10} {method:<18} {wall:7.2f} s  {steps / wall:9.0f} env steps/s  {updates / wall:7.1f} updates/s")
        ratio = statistics.median(m / n for m, n in zip(times["MetaDQN"], times["NaiveAveragingDQN"]))
        fastest = min(times["MetaDQN"]) / min(times["NaiveAveragingDQN"])
        print(f"{name:<10} ratio MetaDQN / naive averaging: {ratio:.2f}x median of pairs, {fastest:.2f}x fastest runs "
              f"({steps} env steps, {updates} updates each)")


if __name__ == "__main__":
    main()
