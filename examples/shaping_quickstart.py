"""Shape CartPole-v1 with a random-network prior and with a hand-written potential, train stock SB3 DQN briefly on
each (and on the raw env), and print the ORIGINAL returns: the ones SB3 logs in ``rollout/ep_rew_mean`` and the
ones of a greedy evaluation on the unshaped env.

Usage::

    OMP_NUM_THREADS=1 python examples/shaping_quickstart.py --timesteps 20000 --seed 0

DQN uses the rl-baselines3-zoo CartPole-v1 hyper-parameters (smaller network); about a minute on one core.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_metashape import PotentialShapingWrapper
from sb3_metashape.shaping.potentials import RandomNetworkPotential


#: rl-baselines3-zoo's DQN hyper-parameters for CartPole-v1, with a [64, 64] network instead of [256, 256]
ZOO_CARTPOLE = dict(learning_rate=2.3e-3, batch_size=64, buffer_size=100_000, learning_starts=1_000,
                    target_update_interval=10, train_freq=256, gradient_steps=128, exploration_fraction=0.16,
                    exploration_final_eps=0.04, policy_kwargs=dict(net_arch=[64, 64]))


def upright_potential(obs: np.ndarray) -> np.ndarray:
    """A hand-designed potential: high when the cart is centred and the pole upright (0 best, -2 at the limits).

    :param obs: CartPole observations, shape ``(n, 4)``: position, velocity, angle, angular velocity
    :return: ``n`` potentials
    """
    return -(np.abs(obs[:, 0]) / 2.4 + np.abs(obs[:, 2]) / 0.2095)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=10)
    args = parser.parse_args()
    th.set_num_threads(1)

    space = gym.make("CartPole-v1").observation_space
    envs = {
        "no shaping": lambda: gym.make("CartPole-v1"),
        "random network": lambda: PotentialShapingWrapper(gym.make("CartPole-v1"),
                                                          RandomNetworkPotential(space, seed=args.seed)),
        "hand potential": lambda: PotentialShapingWrapper(gym.make("CartPole-v1"), upright_potential, gamma=0.99),
    }
    print(f"DQN on CartPole-v1, {args.timesteps} steps, seed {args.seed}: original returns")
    print(f"{'shaping':<16}{'episodes':>9}{'last 10 (logged)':>18}{'greedy eval':>13}")
    for name, make in envs.items():
        model = DQN("MlpPolicy", make(), seed=args.seed, device="cpu", **ZOO_CARTPOLE)
        model.learn(args.timesteps)
        logged = [episode["r"] for episode in model.ep_info_buffer]  # original returns: the Monitor is inside
        eval_env = Monitor(gym.make("CartPole-v1"))
        eval_env.reset(seed=args.seed + 1000)
        mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True)
        print(f"{name:<16}{model._episode_num:>9}{np.mean(logged[-10:]):>18.1f}{mean:>13.1f}")


if __name__ == "__main__":
    main()
