"""Adaptation with the advantage head (Algorithm 2) on unseen CartPoles, against vanilla MAML and DQN from scratch.

    python examples/adaptation.py                    # small default: a few minutes on 2 CPU cores
    python examples/adaptation.py --meta-timesteps 200000 --test-timesteps 30000

All three agents use the same data collection per gradient step. Prints the original evaluation return of each.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_metashape import AdaptiveShapingDQN, MetaDQN, VanillaMAMLDQN
from sb3_metashape.tasks import CartPoles
from sb3_metashape.common.threads import set_torch_threads

AGENT = dict(learning_rate=1e-3, buffer_size=20_000, learning_starts=500, batch_size=64, train_freq=4,
             target_update_interval=500)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meta-timesteps", type=int, default=50_000)
    parser.add_argument("--test-timesteps", type=int, default=10_000)
    parser.add_argument("--n-test-tasks", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/adaptation_example"))
    args = parser.parse_args()
    set_torch_threads()

    train, test = CartPoles().split(100, args.n_test_tasks, seed=args.seed)
    meta = MetaDQN("MlpPolicy", train, seed=args.seed).learn(args.meta_timesteps, progress_bar=True)
    args.out.mkdir(parents=True, exist_ok=True)
    meta.save(args.out / "meta_dqn.zip")

    print(f"\n{'unseen task':<22}{'pole length':>12}{'from scratch':>14}{'vanilla MAML':>14}{'Alg. 2':>10}")
    for task in test:
        returns = []
        for make in (
            lambda env: AdaptiveShapingDQN("MlpPolicy", env, gamma=meta.gamma, n_steps=meta.multi_step,
                                           exploration_initial_eps=1.0, policy_kwargs=dict(meta.policy_kwargs),
                                           seed=args.seed, **AGENT),
            lambda env: VanillaMAMLDQN.from_meta(meta, env, seed=args.seed, **AGENT),
            lambda env: AdaptiveShapingDQN.from_meta(meta, env, seed=args.seed, **AGENT),
        ):
            model = make(task.make_env()).learn(args.test_timesteps)
            eval_env = Monitor(task.make_env())
            eval_env.reset(seed=args.seed + 1000)  # the same evaluation episodes for every method and run
            mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True)
            returns.append(mean)
        print(f"{task.task_id:<22}{task.params['pole_length']:>12.2f}" + "".join(f"{r:>14.1f}" for r in returns[:2])
              + f"{returns[2]:>10.1f}")


if __name__ == "__main__":
    main()
