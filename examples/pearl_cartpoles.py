"""PEARL with MD3QN on CartPoles: meta-train, then meta-test on unseen tasks with PEARL's agent (z inferred from
the task's own transitions, PEARL's loss) and with OURS + PEARL (Algorithm 2 on the context-conditioned network),
with the data collection of the runner's CartPoles agent (one update per 4 env steps).

    python examples/pearl_cartpoles.py                     # a few minutes on 2 CPU cores
    python examples/pearl_cartpoles.py --meta-timesteps 100000

Prints the greedy return of each agent on each unseen task before and after meta-testing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.context import PEARLDQN
from sb3_metashape.meta_test import MetaTestDQN, PEARLAdaptiveShapingDQN, PEARLMetaTestDQN
from sb3_metashape.tasks import CartPoles, Task


def greedy_return(agent: MetaTestDQN, task: Task, seed: int) -> float:
    """Mean greedy return over 5 episodes, the same ones for every agent (z as the agent last inferred it)."""
    eval_env = Monitor(task.make_env())
    eval_env.reset(seed=seed + 1000)
    return float(evaluate_policy(agent, eval_env, n_eval_episodes=5, deterministic=True)[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meta-timesteps", type=int, default=20_000)
    parser.add_argument("--test-timesteps", type=int, default=10_000)
    parser.add_argument("--n-test-tasks", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/pearl_example"))
    args = parser.parse_args()
    set_torch_threads()

    train, test = CartPoles(max_episode_steps=200).split(50, args.n_test_tasks, seed=args.seed)
    meta = PEARLDQN("MlpPolicy", train, steps_per_task=100, gradient_steps=25, buffer_size=5000,
                    target_update_interval=1000, seed=args.seed)
    meta.learn(args.meta_timesteps, progress_bar=True)
    args.out.mkdir(parents=True, exist_ok=True)
    meta.save(args.out / "pearl.zip")

    print(f"\n{'unseen task':<24}{'pole':>6}{'PEARL':>22}{'OURS + PEARL':>22}")
    print(f"{'':<30}{'before -> after':>22}{'before -> after':>22}")
    for task in test:
        cells = []
        for cls in (PEARLMetaTestDQN, PEARLAdaptiveShapingDQN):
            agent = cls.from_meta(args.out / "pearl.zip", task.make_env(), learning_starts=200, train_freq=4,
                                  target_update_interval=1000, seed=args.seed)
            agent.infer_task_variable()  # before any data: z from the prior N(0, I)
            before = greedy_return(agent, task, args.seed)
            agent.learn(args.test_timesteps)
            cells.append(f"{before:8.1f} -> {greedy_return(agent, task, args.seed):6.1f}")
        print(f"{task.task_id:<24}{task.params['pole_length']:>6.2f}" + "".join(f"{c:>22}" for c in cells))


if __name__ == "__main__":
    main()
