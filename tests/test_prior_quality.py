"""Prior quality: what a prior has learned, as numbers (sb3_metashape.experiments.prior_quality), and the paper's Figure
2 as a test.

The fast tests check the metrics on priors whose answers are known (V* itself, V* shifted, constants, a random
network), the CartPoles reference (the controller balances, the value one step before failure is 1, the rollouts are
gymnasium's), and the ``prior-quality`` command.

The slow test: a short MetaDQN run on GridMazes gives a V_theta that ranks the cells of unseen mazes like the true V*,
which a randomly initialised network does not. Settings for a CPU-minutes run: random starts (every part of a map is
seen) and gamma 0.9 (V* = 0.9**(d-1) spreads the values enough to rank after ~30k env steps and 1200 meta-updates; with
the paper's 0.99 the ranking needs a longer run).
"""

import json

import numpy as np
import pytest
from scipy.stats import spearmanr

from sb3_metashape import MetaDQN, Prior
from sb3_metashape.experiments.cli import PRIOR_QUALITY_DOMAINS, main
from sb3_metashape.experiments.config import load_config
from sb3_metashape.shaping import OraclePotential
from sb3_metashape.experiments.prior_quality import (
    REFERENCES,
    cartpole_reference_values,
    controller_actions,
    controller_rollouts,
    maze_reference_values,
    meta_test_tasks,
    prior_quality,
    summarize_quality,
    task_quality,
)
from sb3_metashape.shaping.potentials import RandomNetworkPotential
from sb3_metashape.tasks import CartPoles, GridMazes, Task
from sb3_metashape.tasks.cartpoles import CartPolesVecEnv, PoleLengthCartPoleEnv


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
    model.learn(20_000)
    learned = np.mean([rank_correlation(model.prior(), task) for task in test])
    kwargs = mazes.policy_kwargs  # the same network as the meta-learned one
    random = [np.mean([rank_correlation(RandomNetworkPotential(mazes.observation_space, seed=seed, **kwargs), task)
                       for task in test]) for seed in range(3)]
    assert max(random) < 0.15, random
    # measured with these settings: 0.52 (0.29 after 15k env steps, 0.60 after 30k); random networks: -0.10 to 0.03
    assert learned > 0.2, learned


# --- the prior-quality tool (sb3_metashape.experiments.prior_quality): fast tests ----------------------------------
#: the discounted return of 1000 steps of reward 1 at gamma 0.99: what a balanced rollout gets
BALANCED = (1 - 0.99**1000) / (1 - 0.99)


@pytest.fixture(scope="module")
def mazes():
    return GridMazes().sample(10, seed=0)


@pytest.fixture(scope="module")
def cartpole_reference():
    return cartpole_reference_values(CartPoles().task(0))


def maze_prior(seed: int = 0) -> Prior:
    return RandomNetworkPotential(GridMazes().observation_space, seed=seed, **GridMazes.policy_kwargs)


def test_v_star_is_a_perfect_prior_and_the_cells_next_to_the_goal_are_worth_one(mazes):
    for task in mazes:
        reference = maze_reference_values(task)
        row = task_quality(OraclePotential(task), reference)
        assert (row["spearman"], row["pearson"], row["mae"]) == (1.0, 1.0, 0.0)
        assert (row["near_termination_prior"], row["near_termination_reference"], row["near_termination_mae"]) == \
            (1.0, 1.0, 0.0)
        agents = np.argwhere(reference.near_termination[..., 2] > 0)[:, 1:]  # (row, col) of the agent
        assert len(agents) == row["n_near_termination"] >= 1
        assert (np.abs(agents - np.array(task.params["goal"])).sum(axis=1) == 1).all()
        assert (GridMazes.optimal_values(task)[agents[:, 0], agents[:, 1]] == 1.0).all()
        assert row["n_states"] == (GridMazes.optimal_values(task) > 0).sum()  # the goal is left out


def test_a_shifted_and_a_constant_prior_give_their_mae_exactly(mazes):
    task = mazes[0]
    reference = maze_reference_values(task)
    row = task_quality(lambda obs: OraclePotential(task)(obs) + 0.25, reference)
    assert (row["spearman"], row["pearson"], row["mae"]) == (1.0, 1.0, 0.25)
    assert (row["near_termination_prior"], row["near_termination_mae"]) == (1.25, 0.25)
    row = task_quality(lambda obs: np.zeros(len(obs)), reference)
    assert row["mae"] == round(float(reference.values.mean()), 6) and row["near_termination_mae"] == 1.0
    assert row["spearman"] is None and row["pearson"] is None  # a constant has no ranks


def test_the_summary_is_median_and_iqr_over_the_tasks_where_a_metric_exists():
    rows = [{"spearman": s, "pearson": None, "mae": m, "near_termination_prior": 0.0,
             "near_termination_reference": 1.0, "near_termination_mae": 1.0}
            for s, m in ((0.0, 1.0), (0.5, 2.0), (1.0, 3.0), (None, 6.0))]
    summary = summarize_quality(rows)
    assert summary["n_tasks"] == 4 and summary["pearson"] is None
    assert summary["spearman"] == {"median": 0.5, "q25": 0.25, "q75": 0.75, "mean": 0.5, "n": 3}
    assert summary["mae"] == {"median": 2.5, "q25": 1.75, "q75": 3.75, "mean": 3.0, "n": 4}


def test_a_random_network_is_far_from_v_star(mazes):
    summary = prior_quality(maze_prior(), mazes, "mazes")["summary"]
    # measured on these 10 mazes: Spearman -0.02, Pearson -0.06, MAE 0.92, MAE near the goal 0.97 (seeds 1 and 2:
    # Spearman 0.10 and 0.09, MAE 0.94 and 1.05)
    assert abs(summary["spearman"]["median"]) < 0.3 and abs(summary["pearson"]["median"]) < 0.3
    assert summary["mae"]["median"] > 0.8 and summary["near_termination_mae"]["median"] > 0.8
    assert summary["n_tasks"] == summary["spearman"]["n"] == 10


@pytest.mark.parametrize("pole_length", [0.25, 1.0, 5.0])
def test_the_reference_controller_balances_from_reset_states(pole_length):
    env = CartPolesVecEnv([pole_length] * 20, monitor=False)
    env.seed(0)
    env.reset()
    returns, near_termination = controller_rollouts(env.state, pole_length, 0.99, horizon=1000)
    np.testing.assert_allclose(returns, BALANCED)
    assert len(near_termination) == 0


def test_the_reference_one_step_before_failure_is_one(cartpole_reference):
    # 0.2 rad turning at 2 rad/s: past 12 degrees (0.209 rad) on the next step, whatever the push
    doomed = np.array([[0.0, 0.0, 0.2, 2.0]])
    returns, near_termination = controller_rollouts(doomed, 1.0, 0.99)
    assert returns.tolist() == [1.0] and near_termination.tolist() == doomed.tolist()
    pole_length = CartPoles().task(0).params["pole_length"]
    returns, near_termination = controller_rollouts(cartpole_reference.observations.astype(np.float64), pole_length,
                                                    0.99)
    assert (returns < 99).any() and len(near_termination) > 0  # near-failure states are among the reference states
    again, _ = controller_rollouts(near_termination, pole_length, 0.99)
    assert (again == 1.0).all()
    assert (cartpole_reference.near_termination_values == 1.0).all() and len(cartpole_reference.near_termination)


def test_rollouts_are_the_gymnasium_envs_restored_at_the_state(cartpole_reference):
    task = CartPoles().task(0)
    returns, _ = controller_rollouts(cartpole_reference.observations.astype(np.float64), task.params["pole_length"],
                                     0.99)
    for i in (int(np.argmin(returns)), int(np.argmax(returns))):
        env = PoleLengthCartPoleEnv(task.params["pole_length"])
        env.reset(seed=0)
        env.unwrapped.state = cartpole_reference.observations[i].astype(np.float64)
        total, discount = 0.0, 1.0
        for _ in range(1000):
            _, reward, terminated, _, _ = env.step(int(controller_actions(np.asarray(env.unwrapped.state)[None])[0]))
            total += discount * reward
            discount *= 0.99
            if terminated:
                break
        assert total == pytest.approx(returns[i], rel=1e-9)


def test_a_constant_prior_on_cartpoles_has_the_mae_computed_by_hand(cartpole_reference):
    values = cartpole_reference.values
    assert len(values) == 200 and values.min() >= 1.0 and values.max() == pytest.approx(BALANCED)
    row = task_quality(lambda obs: np.full(len(obs), 50.0), cartpole_reference)
    assert row["mae"] == pytest.approx(np.abs(values - 50.0).mean(), abs=1e-6)
    assert (row["near_termination_prior"], row["near_termination_reference"], row["near_termination_mae"]) == \
        (50.0, 1.0, 49.0)
    assert row["spearman"] is None


def test_the_command_line_prints_the_table_and_writes_the_json(tmp_path, capsys):
    path, other, out = tmp_path / "prior.pt", tmp_path / "other.pt", tmp_path / "quality.json"
    maze_prior(0).save(path)
    maze_prior(1).save(other)
    assert main(["prior-quality", str(path), str(other), "--domain", "mazes", "--n-tasks", "6", "--out", str(out)]) == 0
    table = capsys.readouterr().out.splitlines()
    record = json.loads(out.read_text())
    tasks = meta_test_tasks("mazes", "small", 0, 6)
    expected = prior_quality(Prior.load(path), tasks, "mazes")
    assert record["task_indices"] == [task.index for task in tasks] and len(record["priors"]) == 2
    assert record["priors"][0]["summary"] == expected["summary"] and record["priors"][0]["tasks"] == expected["tasks"]
    assert table[0].split()[:4] == ["prior", "Spearman", "Pearson", "MAE"] and len(table) == 3
    assert [entry["path"] for entry in record["priors"]] == [str(path), str(other)] and str(other) in table[2]
    assert table[1].split() == [str(path), *(f"{expected['summary'][m]['median']:.3f}" for m in (
        "spearman", "pearson", "mae", "near_termination_prior", "near_termination_reference", "near_termination_mae"))]
    # above the config's n_test, the split is drawn with n_test = n_tasks: its first tasks are the sweep's
    config = load_config("mazes", "small")
    _, sweep_test = GridMazes(**config["distribution"]).split(config["split"]["n_train"], config["split"]["n_test"], 0)
    assert record["task_indices"][:len(sweep_test)] == [task.index for task in sweep_test]
    assert PRIOR_QUALITY_DOMAINS == tuple(REFERENCES)


def test_a_corrupt_missing_or_mismatched_prior_file_is_a_clear_error(tmp_path, capsys):
    path = tmp_path / "prior.pt"
    maze_prior().save(path)
    path.write_bytes(path.read_bytes()[:-10])
    cartpole = tmp_path / "cartpole.pt"
    RandomNetworkPotential(CartPoles().observation_space, seed=0).save(cartpole)
    for prior, message in ((path, "is truncated or corrupt"), (tmp_path / "none.pt", "no prior file at"),
                           (cartpole, "observation space does not match the prior's: shape (8, 8, 3) != (4,)")):
        assert main(["prior-quality", str(prior), "--domain", "mazes", "--n-tasks", "2"]) == 1
        error = capsys.readouterr().err
        assert error.startswith("sb3-metashape: error: ") and str(prior) in error and message in error, error
