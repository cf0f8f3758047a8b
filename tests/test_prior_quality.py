"""The paper's Figure 2 as a test: a short MetaDQN run on GridMazes gives a V_theta that ranks the cells of unseen
mazes like the true V*, which a randomly initialised network does not.

Settings for a CPU-minutes run: random starts (every part of a map is seen) and gamma 0.9 (V* = 0.9**(d-1) spreads
the values enough to rank after ~30k env steps and 1200 meta-updates; with the paper's 0.99 the ranking needs a longer run).
"""

import numpy as np
import pytest
from scipy.stats import spearmanr

from sb3_metashape import MetaDQN, Prior
from sb3_metashape.shaping.potentials import RandomNetworkPotential
from sb3_metashape.tasks import GridMazes, Task


def rank_correlation(prior: Prior, task: Task) -> float:
    """Spearman(V, V*) over the free cells other than the goal."""
    cells, observations = GridMazes.free_cell_observations(task)
    keep = ~(cells == np.array(task.params["goal"])).all(axis=1)
    true = GridMazes.optimal_values(task)[cells[keep, 0], cells[keep, 1]]
    return float(spearmanr(prior(observations[keep]), true).statistic)


@pytest.mark.slow
def test_meta_learned_prior_ranks_unseen_maze_cells_like_v_star():
    mazes = GridMazes(gamma=0.9, max_episode_steps=50, random_start=True)
    train, test = mazes.split(100, 10, seed=0)
    model = MetaDQN("CnnPolicy", train, seed=0, meta_batch_size=10, steps_per_task=50, gradient_steps=20,
                    batch_size=32, buffer_size=2000, exploration_fraction=0.5, target_update_interval=500)
    model.learn(30_000)
    learned = np.mean([rank_correlation(model.prior(), task) for task in test])
    kwargs = mazes.policy_kwargs  # the same network as the meta-learned one
    random = [np.mean([rank_correlation(RandomNetworkPotential(mazes.observation_space, seed=seed, **kwargs), task)
                       for task in test]) for seed in range(3)]
    assert max(random) < 0.15, random
    # measured with these settings: 0.55, 0.46, 0.28 for seeds 0, 1, 2; random networks: -0.10 to 0.03
    assert learned > 0.2, learned
