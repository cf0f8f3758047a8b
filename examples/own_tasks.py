"""Your own task distribution, from a gymnasium env with a parameter to a saved prior that shapes a new task.

    python examples/own_tasks.py                        # CartPole with gravity in [5, 15]
    python examples/own_tasks.py --family minigrid      # MiniGrid two-wall crossing layouts (pip install "sb3-metashape[minigrid]")

The family is a :class:`~sb3_metashape.tasks.TaskDistribution`: ``params(k)`` gives task ``k``'s parameters and
``make_env(params)`` builds its env. The script splits it, meta-trains ``MetaDQN`` on the training tasks, saves the
prior, and trains stock SB3 DQN on a held-out task with and without ``PotentialShapingWrapper(env, prior)``, both
with :data:`DQN_SETTINGS`. It prints the greedy policy's original return after training, averaged over
``--eval-episodes`` episodes. One task and one seed rank nothing (``sb3-metashape reproduce`` does): the script shows
the path.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control import CartPoleEnv
from stable_baselines3 import DQN
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_metashape import MetaDQN, PotentialShapingWrapper
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.tasks import TaskDistribution, TaskSampler


#: the stock DQN of both runs, with and without the prior: SB3's DQN at the MiniGrid sweep's shaping-case settings
#: (configs/minigrid.yaml's test.agent, and the 3-step returns and target update that tuning chose for every method)
DQN_SETTINGS = {"learning_starts": 200, "learning_rate": 5e-4, "buffer_size": 50_000, "n_steps": 3,
                "target_update_interval": 500}


def gravity(index: int) -> dict[str, float]:
    """Task ``index``'s parameters: the same for the same index in every process (a generator seeded with it)."""
    return {"gravity": float(np.random.default_rng(index).uniform(5.0, 15.0))}


def make_gravity_cartpole(params: dict[str, float]) -> gym.Env:
    """A CartPole whose gravity is the task's, with 200-step episodes."""
    env = CartPoleEnv()
    env.gravity = params["gravity"]
    return gym.wrappers.TimeLimit(env, max_episode_steps=200)


def family(name: str) -> tuple[TaskSampler, str]:
    """The task distribution called ``name`` and the MD3QN policy alias for its observations."""
    if name == "gravity-cartpoles":
        return TaskDistribution("gravity-cartpoles", gravity, make_gravity_cartpole), "MlpPolicy"
    from sb3_metashape.tasks import minigrid_layouts

    return minigrid_layouts("MiniGrid-SimpleCrossingS9N2-v0", max_steps=100), "CnnPolicy"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--family", choices=("gravity-cartpoles", "minigrid"), default="gravity-cartpoles")
    parser.add_argument("--meta-timesteps", type=int, default=20_000, help="env steps of meta-training")
    parser.add_argument("--test-timesteps", type=int, default=10_000, help="env steps of each DQN run")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/own_tasks"))
    args = parser.parse_args()
    set_torch_threads(1)

    tasks, policy = family(args.family)
    train, test = tasks.split(n_train=30, n_test=2, seed=args.seed)  # disjoint, the same for the same seed
    meta = MetaDQN(policy, train, policy_kwargs=tasks.policy_kwargs, meta_batch_size=10, steps_per_task=50,
                   gradient_steps=10, seed=args.seed)
    meta.learn(args.meta_timesteps, progress_bar=True)
    prior_path = args.out / "prior.pt"
    args.out.mkdir(parents=True, exist_ok=True)
    meta.save_prior(prior_path)
    print(f"meta-trained on {len(train)} tasks of {tasks.name}; prior saved to {prior_path}")

    task = test[0]  # a task meta-training never saw
    print(f"held-out task {task.task_id} {task.params}: greedy return after {args.test_timesteps} DQN steps")
    for label, env in (("DQN", task.make_env()), ("DQN + prior", PotentialShapingWrapper(task.make_env(), prior_path))):
        model = DQN(policy, env, policy_kwargs=tasks.policy_kwargs, seed=args.seed, device="cpu", **DQN_SETTINGS)
        model.learn(args.test_timesteps)
        eval_env = task.make_env()  # the unshaped task, its episodes seeded: the same output for the same --seed
        eval_env.reset(seed=args.seed)
        mean, std = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes)
        print(f"  {label:<12} {mean:8.2f} +- {std:.2f}")


if __name__ == "__main__":
    main()
