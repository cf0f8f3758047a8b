"""POLICY-BASED MAML (MAML-RL) on CartPoles: meta-train, then policy-gradient steps on unseen tasks from theta and
from a random init, with the data collection of the runner's CartPoles agent (one update per 4 env steps).

    python examples/policy_maml_cartpoles.py                     # a few minutes on 2 CPU cores
    python examples/policy_maml_cartpoles.py --meta-timesteps 400000

Prints the greedy return of each agent on each unseen task before and after meta-testing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.meta_test import PolicyGradient
from sb3_metashape.policy_maml import PolicyMAML
from sb3_metashape.tasks import CartPoles, Task


def greedy_return(agent: PolicyGradient, task: Task, seed: int) -> float:
    """Mean greedy return over 5 episodes, the same ones for every agent."""
    eval_env = Monitor(task.make_env())
    eval_env.reset(seed=seed + 1000)
    return float(evaluate_policy(agent, eval_env, n_eval_episodes=5, deterministic=True)[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meta-timesteps", type=int, default=20_000)
    parser.add_argument("--test-timesteps", type=int, default=10_000)
    parser.add_argument("--n-test-tasks", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/policy_maml_example"))
    args = parser.parse_args()
    set_torch_threads()

    train, test = CartPoles(max_episode_steps=200).split(50, args.n_test_tasks, seed=args.seed)
    meta = PolicyMAML("MlpPolicy", train, steps_per_task=100, gradient_steps=25, seed=args.seed)
    meta.learn(args.meta_timesteps, progress_bar=True)
    args.out.mkdir(parents=True, exist_ok=True)
    meta.save(args.out / "policy_maml.zip")

    print(f"\n{'unseen task':<24}{'pole':>6}{'random init':>22}{'from theta':>22}")
    print(f"{'':<30}{'before -> after':>22}{'before -> after':>22}")
    for task in test:
        cells = []
        for agent in (
            PolicyGradient("MlpPolicy", task.make_env(), learning_rate=meta.inner_learning_rate, n_steps=4,
                           learning_starts=200, policy_kwargs=dict(meta.policy_kwargs), seed=args.seed),
            PolicyGradient.from_meta(args.out / "policy_maml.zip", task.make_env(), n_steps=4, learning_starts=200,
                                     seed=args.seed),
        ):
            before = greedy_return(agent, task, args.seed)
            agent.learn(args.test_timesteps)
            cells.append(f"{before:8.1f} -> {greedy_return(agent, task, args.seed):6.1f}")
        print(f"{task.task_id:<24}{task.params['pole_length']:>6.2f}" + "".join(f"{c:>22}" for c in cells))


if __name__ == "__main__":
    main()
