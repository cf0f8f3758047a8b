"""Meta-train a shaping prior on 8x8 pixel grid mazes and look at what it learned (the paper's Figure 2).

    python examples/meta_train_mazes.py              # small default: a few minutes on 2 CPU cores
    python examples/meta_train_mazes.py --meta-timesteps 300000

Prints, for unseen mazes, the Spearman rank correlation between the prior V_theta and the true V* over all free
cells, against a randomly initialised network. It draws both value maps of one maze in text, then trains stock DQN
with and without the prior and prints the original returns.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr
from stable_baselines3 import DQN
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_metashape import MetaDQN, PotentialShapingWrapper, Prior
from sb3_metashape.shaping.potentials import RandomNetworkPotential
from sb3_metashape.tasks import GridMazes, Task
from sb3_metashape.common.threads import set_torch_threads


def value_map(prior: Prior, task: Task) -> np.ndarray:
    """``prior`` at every free cell of the maze (NaN at walls)."""
    cells, observations = GridMazes.free_cell_observations(task)
    values = np.full(task.params["walls"].shape, np.nan)
    values[cells[:, 0], cells[:, 1]] = prior(observations)
    return values


def rank_correlation(prior: Prior, task: Task) -> float:
    """Spearman correlation of the prior with V* over the free cells other than the goal."""
    cells, observations = GridMazes.free_cell_observations(task)
    keep = ~(cells == np.array(task.params["goal"])).all(axis=1)
    true = GridMazes.optimal_values(task)[cells[keep, 0], cells[keep, 1]]
    return float(spearmanr(prior(observations[keep]), true).statistic)


def draw(values: np.ndarray, task: Task) -> list[str]:
    lines = []
    for r, row in enumerate(values):
        cells = []
        for c, v in enumerate(row):
            cells.append("  ## " if np.isnan(v) else ("   G " if (r, c) == tuple(task.params["goal"]) else f"{v:5.2f}"))
        lines.append(" ".join(cells))
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meta-timesteps", type=int, default=60_000)
    parser.add_argument("--test-timesteps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/mazes_example"))
    args = parser.parse_args()
    set_torch_threads()

    mazes = GridMazes(random_start=True)  # episodes start anywhere: every part of a map is seen
    train, test = mazes.split(n_train=200, n_test=10, seed=args.seed)
    meta = MetaDQN("CnnPolicy", train, seed=args.seed, steps_per_task=50, gradient_steps=20,
                   exploration_fraction=0.5, target_update_interval=500, buffer_size=2000)
    meta.learn(args.meta_timesteps, progress_bar=True)
    prior = meta.save_prior(args.out / "prior.pt")
    random_prior = RandomNetworkPotential(mazes.observation_space, seed=args.seed,
                                          features_extractor_class=type(meta.q_net.features_extractor))

    ours = [rank_correlation(prior, task) for task in test]
    rand = [rank_correlation(random_prior, task) for task in test]
    print(f"\nSpearman(V, V*) over {len(test)} unseen mazes: meta-learned {np.mean(ours):.3f}, "
          f"random network {np.mean(rand):.3f}")
    task = test[0]
    print(f"\n{task.task_id}: V_theta (left) and true V* (right)")
    for left, right in zip(draw(value_map(prior, task), task),
                           draw(np.where(task.params["walls"], np.nan, GridMazes.optimal_values(task)), task)):
        print(left, "   |   ", right)

    print(f"\n{'unseen maze':<22}{'DQN':>8}{'DQN + prior':>14}")
    for task in test[:2]:
        returns = []
        for shaped in (False, True):
            env = PotentialShapingWrapper(task.make_env(), prior) if shaped else task.make_env()
            model = DQN("CnnPolicy", env, policy_kwargs=GridMazes.policy_kwargs, seed=args.seed, device="cpu",
                        learning_starts=500, exploration_fraction=0.3, target_update_interval=500)
            model.learn(args.test_timesteps)
            eval_env = Monitor(task.make_env())
            eval_env.reset(seed=args.seed + 1000)  # the same evaluation episodes with and without the prior
            mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=5, deterministic=True)
            returns.append(mean)
        print(f"{task.task_id:<22}{returns[0]:>8.2f}{returns[1]:>14.2f}")


if __name__ == "__main__":
    main()
