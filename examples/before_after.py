"""What the meta-test examples share: their command line and a table of each agent's greedy return on each unseen
CartPoles task before and after meta-testing."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path

from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_metashape.tasks import Task

__all__ = ["greedy_return", "parse_args", "print_before_after"]


def parse_args(doc: str, out: str, methods: Sequence[str] = ()) -> argparse.Namespace:
    """``--meta-timesteps``, ``--test-timesteps``, ``--n-test-tasks``, ``--seed``, ``--out`` (default ``out``) and,
    where ``methods`` are given, ``--method`` (default the first)."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    if methods:
        parser.add_argument("--method", choices=list(methods), default=methods[0])
    parser.add_argument("--meta-timesteps", type=int, default=20_000)
    parser.add_argument("--test-timesteps", type=int, default=10_000)
    parser.add_argument("--n-test-tasks", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(out))
    return parser.parse_args()


def greedy_return(agent: BaseAlgorithm, task: Task, seed: int) -> float:
    """Mean greedy return over 5 episodes, the same ones for every agent."""
    eval_env = Monitor(task.make_env())
    eval_env.reset(seed=seed + 1000)
    return float(evaluate_policy(agent, eval_env, n_eval_episodes=5, deterministic=True)[0])


def print_before_after(tasks: Sequence[Task], names: Sequence[str],
                       agents: Callable[[Task], Sequence[BaseAlgorithm]], test_timesteps: int, seed: int) -> None:
    """For each task, build ``agents(task)`` (one per name), learn ``test_timesteps`` each, and print one row of
    greedy returns ``before -> after``."""
    print(f"\n{'unseen task':<24}{'pole':>6}" + "".join(f"{name:>22}" for name in names))
    print(f"{'':<30}" + f"{'before -> after':>22}" * len(names))
    for task in tasks:
        cells = []
        for agent in agents(task):
            before = greedy_return(agent, task, seed)
            agent.learn(test_timesteps)
            cells.append(f"{before:8.1f} -> {greedy_return(agent, task, seed):6.1f}")
        print(f"{task.task_id:<24}{task.params['pole_length']:>6.2f}" + "".join(f"{c:>22}" for c in cells))
