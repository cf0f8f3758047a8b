"""Different action spaces (section 5.5): a prior meta-trained with discrete actions shapes DDPG on continuous
CartPoles.

    python examples/shaping_ddpg.py                  # small default: a few minutes on 2 CPU cores
    python examples/shaping_ddpg.py --prior runs/cartpoles_example/prior.pt

Without ``--prior``, a prior is meta-trained first on discrete CartPoles. Prints the original evaluation return of
DDPG with and without the prior on unseen tasks.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from stable_baselines3 import DDPG
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise

from sb3_metashape import MetaDQN, PotentialShapingWrapper, Prior
from sb3_metashape.tasks import CartPoles, ContinuousCartPoles
from sb3_metashape.common.threads import set_torch_threads

#: DDPG explores only through its action noise (SB3's default is none): Gaussian noise of 0.1 on the action in [-1, 1]
DDPG_KWARGS = dict(learning_rate=1e-3, buffer_size=20_000, learning_starts=500, batch_size=64, train_freq=4,
                   gradient_steps=1, policy_kwargs={"net_arch": [64, 64]},
                   action_noise=NormalActionNoise(np.zeros(1), np.full(1, 0.1)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--prior", type=Path, default=None, help="a saved prior (default: meta-train one)")
    parser.add_argument("--meta-timesteps", type=int, default=50_000)
    parser.add_argument("--test-timesteps", type=int, default=10_000)
    parser.add_argument("--n-test-tasks", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/ddpg_example"))
    args = parser.parse_args()
    set_torch_threads()

    train, test = CartPoles().split(100, args.n_test_tasks, seed=args.seed)
    if args.prior is None:
        meta = MetaDQN("MlpPolicy", train, seed=args.seed).learn(args.meta_timesteps, progress_bar=True)
        prior = meta.save_prior(args.out / "prior.pt")
    else:
        prior = Prior.load(args.prior)

    continuous = ContinuousCartPoles()
    print(f"\n{'unseen task':<33}{'pole length':>12}{'DDPG':>10}{'DDPG + prior':>15}")
    for task in test:
        ctask = continuous.task(task.index)  # the same pole length, Box(-1, 1) actions
        returns = []
        for shaped in (False, True):
            env = PotentialShapingWrapper(ctask.make_env(), prior) if shaped else ctask.make_env()
            model = DDPG("MlpPolicy", env, seed=args.seed, device="cpu", **DDPG_KWARGS).learn(args.test_timesteps)
            eval_env = Monitor(ctask.make_env())
            eval_env.reset(seed=args.seed + 1000)  # the same evaluation episodes with and without the prior
            mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True)
            returns.append(mean)
        print(f"{ctask.task_id:<33}{ctask.params['pole_length']:>12.2f}{returns[0]:>10.1f}{returns[1]:>15.1f}")


if __name__ == "__main__":
    main()
