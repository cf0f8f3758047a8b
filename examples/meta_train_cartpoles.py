"""Meta-train a shaping prior on CartPoles, save it, and train stock SB3 DQN on unseen tasks with and without it.

    python examples/meta_train_cartpoles.py                  # small default: a few minutes on 2 CPU cores
    python examples/meta_train_cartpoles.py --meta-timesteps 200000 --test-timesteps 50000

Prints the original (unshaped) evaluation return of DQN with and without the prior on each unseen task, and writes
``prior.pt``, ``meta_dqn.zip`` and ``results.json`` under ``--out``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from stable_baselines3 import DQN
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_metashape import MetaDQN, PotentialShapingWrapper, Prior
from sb3_metashape.tasks import CartPoles, Task
from sb3_metashape.common.threads import set_torch_threads

DQN_KWARGS = dict(learning_rate=1e-3, buffer_size=20_000, learning_starts=1_000, batch_size=64, train_freq=4,
                  target_update_interval=500, exploration_fraction=0.2, exploration_final_eps=0.02,
                  policy_kwargs={"net_arch": [32, 32]})


def train_dqn(task: Task, prior: Prior | None, timesteps: int, seed: int) -> float:
    """Stock DQN on ``task`` (shaped by ``prior`` if given); mean original return of the greedy policy."""
    env = task.make_env() if prior is None else PotentialShapingWrapper(task.make_env(), prior)
    model = DQN("MlpPolicy", env, seed=seed, device="cpu", **DQN_KWARGS).learn(timesteps)
    eval_env = Monitor(task.make_env())
    eval_env.reset(seed=seed + 1000)  # the same evaluation episodes with and without the prior
    mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True)
    return float(mean)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meta-timesteps", type=int, default=50_000, help="env steps of meta-training")
    parser.add_argument("--test-timesteps", type=int, default=15_000, help="env steps of each DQN run")
    parser.add_argument("--n-test-tasks", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/cartpoles_example"))
    args = parser.parse_args()
    set_torch_threads()

    train, test = CartPoles().split(n_train=100, n_test=args.n_test_tasks, seed=args.seed)
    meta = MetaDQN("MlpPolicy", train, seed=args.seed, verbose=0, meta_batch_size=10, steps_per_task=50,
                   gradient_steps=10, learning_rate=1e-3, inner_learning_rate=0.01)
    meta.learn(args.meta_timesteps, progress_bar=True)
    args.out.mkdir(parents=True, exist_ok=True)
    meta.save(args.out / "meta_dqn.zip")
    prior = meta.save_prior(args.out / "prior.pt")
    print(f"meta-trained on {len(train)} CartPoles tasks: {meta.meta_iterations} meta-iterations, "
          f"prior saved to {args.out / 'prior.pt'}")

    rows = []
    print(f"\n{'unseen task':<22}{'pole length':>12}{'DQN':>10}{'DQN + prior':>14}")
    for task in test:
        plain = train_dqn(task, None, args.test_timesteps, args.seed)
        shaped = train_dqn(task, prior, args.test_timesteps, args.seed)
        rows.append({"task": task.task_id, "pole_length": task.params["pole_length"], "no_shaping": plain,
                     "ours": shaped})
        print(f"{task.task_id:<22}{task.params['pole_length']:>12.2f}{plain:>10.1f}{shaped:>14.1f}")
    means = {key: float(np.mean([row[key] for row in rows])) for key in ("no_shaping", "ours")}
    print(f"{'mean':<34}{means['no_shaping']:>10.1f}{means['ours']:>14.1f}")
    (args.out / "results.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                                       "tasks": rows, "mean": means}, indent=2))


if __name__ == "__main__":
    main()
