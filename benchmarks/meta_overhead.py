"""Wall time of MetaDQN against the naive-averaging baseline with the same env interactions, updates and batch
sizes, on CartPoles and GridMazes, in one run.

    python benchmarks/meta_overhead.py                 # both domains, default settings
    python benchmarks/meta_overhead.py --domain cartpoles --timesteps 50000 --repeats 3
    python benchmarks/meta_overhead.py --first-order      # first-order MAML (the default is second order)
    python benchmarks/meta_overhead.py --meta-gradient batched   # another form of the meta-gradient than "auto"

Prints, per domain, each method's median wall time, env steps/s, updates/s and time per update, and the ratio
MetaDQN / naive averaging two ways: the median of the ratios of interleaved pairs (so that background load hits both
alike) and the ratio of each method's fastest run (the least disturbed: other processes only add time to these
deterministic runs). Last, the share of naive averaging's time spent in updates, how much more a MetaDQN update
costs, and the most a MetaDQN update may cost for a wall ratio of 1.05x or 1.2x at these settings (the wall ratio is
``1 + share * (update cost ratio - 1)``, the rest of the run being the same for both).
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass

from sb3_metashape import MetaDQN, NaiveAveragingDQN
from sb3_metashape.meta_dqn import META_LOSSES
from sb3_metashape.multitask_dqn import MultiTaskDQN
from sb3_metashape.tasks import CartPoles, GridMazes, TaskSampler
from sb3_metashape.threads import set_torch_threads

DOMAINS: dict[str, tuple[type[TaskSampler], str]] = {"cartpoles": (CartPoles, "MlpPolicy"),
                                                     "mazes": (GridMazes, "CnnPolicy")}


@dataclass
class Run:
    """One timed ``learn``: wall seconds, the part spent in the updates (``train``), env steps and updates."""

    wall: float
    updates_wall: float
    steps: int
    updates: int


def timed_run(cls: type[MultiTaskDQN], policy: str, train: TaskSampler, timesteps: int,
              settings: dict, meta_settings: dict) -> Run:
    model = cls(policy, train, seed=0, device="cpu", **settings, **(meta_settings if cls is MetaDQN else {}))
    update_seconds = 0.0
    update = model.train

    def timed_update(gradient_steps: int, batch_size: int) -> None:
        nonlocal update_seconds
        start = time.perf_counter()
        update(gradient_steps, batch_size)
        update_seconds += time.perf_counter() - start

    model.train = timed_update  # type: ignore[method-assign]
    start = time.perf_counter()
    model.learn(timesteps)
    return Run(time.perf_counter() - start, update_seconds, model.num_timesteps, model._n_updates)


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
        runs: dict[str, list[Run]] = {"MetaDQN": [], "NaiveAveragingDQN": []}
        for _ in range(args.repeats):
            for cls in (MetaDQN, NaiveAveragingDQN):
                runs[cls.__name__].append(timed_run(cls, policy, train, args.timesteps, settings, meta_settings))
        counts = {method: {(run.steps, run.updates) for run in method_runs} for method, method_runs in runs.items()}
        assert counts["MetaDQN"] == counts["NaiveAveragingDQN"] and len(counts["MetaDQN"]) == 1, counts
        steps, updates = runs["MetaDQN"][0].steps, runs["MetaDQN"][0].updates
        for method, method_runs in runs.items():
            wall = statistics.median(run.wall for run in method_runs)
            update_ms = statistics.median(run.updates_wall for run in method_runs) / updates * 1e3
            print(f"{name:<10} {method:<18} {wall:7.2f} s  {steps / wall:9.0f} env steps/s  {updates / wall:7.1f} "
                  f"updates/s  {update_ms:6.2f} ms per update")
        meta, naive = runs["MetaDQN"], runs["NaiveAveragingDQN"]
        ratio = statistics.median(m.wall / n.wall for m, n in zip(meta, naive))
        fastest = min(run.wall for run in meta) / min(run.wall for run in naive)
        print(f"{name:<10} ratio MetaDQN / naive averaging: {ratio:.2f}x median of pairs, {fastest:.2f}x fastest runs "
              f"({steps} env steps, {updates} updates each)")
        # wall ratio = 1 + share * (update ratio - 1), with share = the baseline's time in updates: what a target
        # ratio asks of MetaDQN's updates at these settings
        share = statistics.median(run.updates_wall / run.wall for run in naive)
        update_ratio = statistics.median(m.updates_wall / n.updates_wall for m, n in zip(meta, naive))
        print(f"{name:<10} updates: {share:.0%} of naive averaging's time; a MetaDQN update costs {update_ratio:.2f}x "
              f"a naive one (median of pairs); a wall ratio of 1.05x would need <= {1 + 0.05 / share:.2f}x, "
              f"1.2x <= {1 + 0.2 / share:.2f}x")


if __name__ == "__main__":
    main()
