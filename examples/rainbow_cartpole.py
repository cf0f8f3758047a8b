"""Train Rainbow with its default hyper-parameters on CartPole-v1 and report the mean evaluation return.

Usage::

    OMP_NUM_THREADS=1 python examples/rainbow_cartpole.py --seed 0 --timesteps 50000

Acceptance: mean return >= 150 over the evaluation episodes (seed 0, 50k steps).
"""

import argparse
import time

import gymnasium as gym
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_metashape.rainbow import Rainbow


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timesteps", type=int, default=50_000)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--verbose", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)

    start = time.time()
    model = Rainbow("MlpPolicy", "CartPole-v1", verbose=args.verbose, seed=args.seed)
    model.learn(args.timesteps)
    train_seconds = time.time() - start

    eval_env = Monitor(gym.make("CartPole-v1"))
    eval_env.reset(seed=args.seed + 1000)
    mean_return, std_return = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True)
    print(
        f"Rainbow CartPole-v1 seed={args.seed} steps={args.timesteps}: "
        f"mean eval return {mean_return:.1f} +/- {std_return:.1f} over {args.eval_episodes} episodes "
        f"(train {train_seconds:.0f}s)"
    )


if __name__ == "__main__":
    main()
