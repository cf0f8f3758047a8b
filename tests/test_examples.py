"""The examples on tiny budgets: the README's main example (``examples/shaping_mazes.py``: its table, its numbers and
its figure), the CartPoles meta-training example, the meta-test examples and the own-tasks walk-through."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sb3_metashape import priors

_EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "meta_train_cartpoles.py"


def test_readme_example_shapes_dqn_with_the_shipped_maze_prior_on_maps_it_never_trained_on(tmp_path):
    out = tmp_path / "example"
    run = subprocess.run([sys.executable, str(_EXAMPLE.with_name("shaping_mazes.py")), "--maps", "2",
                          "--test-timesteps", "600", "--eval-freq", "200", "--eval-episodes", "1", "--out", str(out)],
                         capture_output=True, text=True, timeout=600, check=True)
    results = json.loads((out / "results.json").read_text())
    assert results["eval_steps"] == [200, 400, 600] and results["prior"] == "mazes-ours"
    held_out = [row["task_index"] for row in priors.record("mazes-ours")["quality"]["tasks"]]
    assert [row["index"] for row in results["maps"]] == held_out[:2]  # the test maps of the prior's split
    variants = ("DQN", "DQN + prior", "DQN + V* (limit)")
    for variant in variants:
        runs = [row[variant] for row in results["maps"]]
        for entry in runs:  # success AUC is the mean of the greedy success curve, the final rate its last point
            assert len(entry["curve"]) == 3 and all(0.0 <= x <= 1.0 for x in entry["curve"])
            assert entry["auc"] == pytest.approx(np.mean(entry["curve"])) and entry["final"] == entry["curve"][-1]
            assert entry["solved"] == (entry["final"] == 1.0)
        summary = results["summary"][variant]
        assert summary["auc_mean"] == pytest.approx(np.mean([entry["auc"] for entry in runs]))
        assert summary["solved"] == sum(entry["solved"] for entry in runs)
    lines = run.stdout.splitlines()
    mean = next(line for line in lines if line.startswith("mean "))  # the table's mean row: AUC / final per variant
    assert mean.split()[1:] == [token for v in variants for token in (f"{results['summary'][v]['auc_mean']:.2f}", "/",
                                                                      f"{results['summary'][v]['final_mean']:.2f}")]
    solved = next(line for line in lines if line.startswith("maps solved"))
    assert solved.split()[2:] == [token for v in variants for token in (str(results["summary"][v]["solved"]), "of", "2")]
    assert (out / "learning_curves.png").stat().st_size > 1000


def test_the_maze_examples_meta_train_is_the_sweep_job_that_made_the_shipped_prior(tmp_path):
    """``--meta-train`` (``MetaDQN("CnnPolicy", maps)``, the user-facing path) gives the prior that the runner's
    meta-training job of the shipped prior gives, at a tiny budget: same settings, seed and maps."""
    from sb3_metashape import Prior
    from sb3_metashape.experiments.config import load_config, merge
    from sb3_metashape.experiments.methods import METHODS
    from sb3_metashape.experiments.runner import META_TRAIN, Job
    from sb3_metashape.tasks import TaskSet

    subprocess.run([sys.executable, str(_EXAMPLE.with_name("shaping_mazes.py")), "--meta-train", "--meta-timesteps",
                    "1000", "--maps", "1", "--test-timesteps", "300", "--eval-freq", "300", "--eval-episodes", "1",
                    "--workers", "1", "--out", str(tmp_path)], capture_output=True, text=True, timeout=600, check=True)
    split = priors.record("mazes-ours")["split"]
    config = merge(load_config("mazes", "paper"), {"meta": {"total_timesteps": 1000}})
    ctx = Job(META_TRAIN, "mazes", "ours", split["seed"], config).context()
    train, test = ctx.distribution.split(split["n_train"], split["n_test"], seed=split["seed"])
    train = TaskSet(ctx.distribution, list(train), name="sweep-train")  # as the runner rebuilds it from the indices
    METHODS["ours"].meta_train.model(ctx, train).learn(1000).save_prior(tmp_path / "sweep.pt")
    observations = np.concatenate([ctx.distribution.free_cell_observations(task)[1] for task in test])
    example, sweep = Prior.load(tmp_path / "prior.pt"), Prior.load(tmp_path / "sweep.pt")
    np.testing.assert_array_equal(example(observations), sweep(observations))


def test_cartpoles_example_reports_auc_and_final_return_of_each_run(tmp_path):
    out = tmp_path / "example"
    run = subprocess.run([sys.executable, str(_EXAMPLE), "--meta-timesteps", "1000", "--test-timesteps", "600",
                          "--eval-freq", "200", "--n-test-tasks", "2", "--out", str(out)],
                         capture_output=True, text=True, timeout=600, check=True)
    results = json.loads((out / "results.json").read_text())
    assert results["eval_steps"] == [200, 400, 600] and len(results["tasks"]) == 2
    held_out = [row["task_index"] for row in priors.record("cartpoles-ours")["quality"]["tasks"]]
    assert [task["task"] for task in results["tasks"]] == [f"cartpoles/{k}" for k in held_out[:2]]  # never trained on
    for variant in ("DQN", "DQN + prior", "DQN + shipped prior"):
        runs = [task[variant] for task in results["tasks"]]
        for entry in runs:  # AUC is the mean of the greedy curve, the final return its last point
            assert len(entry["curve"]) == 3
            assert entry["auc"] == pytest.approx(np.mean(entry["curve"])) and entry["final"] == entry["curve"][-1]
        assert results["mean"][variant]["auc"] == pytest.approx(np.mean([entry["auc"] for entry in runs]))
    lines = run.stdout.splitlines()
    assert "DQN + prior AUC / final" in run.stdout and "DQN + shipped prior AUC / final" in run.stdout
    mean = next(line for line in lines if line.startswith("mean "))  # the table's mean row: AUC / final per variant
    assert mean.split()[1:] == [token for v in ("DQN", "DQN + prior", "DQN + shipped prior")
                                for token in (f"{results['mean'][v]['auc']:.1f}", "/",
                                              f"{results['mean'][v]['final']:.1f}")]
    assert (out / "learning_curves.png").stat().st_size > 1000 and (out / "prior.pt").is_file()


@pytest.mark.parametrize("script, options, model", [("policy_maml_cartpoles.py", [], "policy_maml.zip"),
                                                    ("context_cartpoles.py", [], "pearl.zip"),
                                                    ("context_cartpoles.py", ["--method", "mql"], "mql.zip")])
def test_meta_test_examples_print_each_agent_before_and_after(script, options, model, tmp_path):
    run = subprocess.run([sys.executable, str(_EXAMPLE.with_name(script)), *options, "--meta-timesteps", "1000",
                          "--test-timesteps", "300", "--n-test-tasks", "1", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=600, check=True)
    row = run.stdout.strip().splitlines()[-1]
    assert row.startswith("cartpoles/") and row.count("->") == 2
    assert (tmp_path / model).is_file()


@pytest.mark.parametrize("family", ["gravity-cartpoles", "minigrid"])
def test_own_tasks_example_meta_trains_a_family_and_shapes_a_held_out_task(family, tmp_path):
    if family == "minigrid":
        pytest.importorskip("minigrid")
    run = subprocess.run([sys.executable, str(_EXAMPLE.with_name("own_tasks.py")), "--family", family,
                          "--meta-timesteps", "1000", "--test-timesteps", "300", "--eval-episodes", "1",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=600, check=True)
    lines = run.stdout.strip().splitlines()
    assert lines[-3].startswith(f"held-out task {family}")  # the distribution's name starts its task ids
    assert re.fullmatch(r"DQN +-?[\d.]+ \+- [\d.]+", lines[-2].strip())
    assert re.fullmatch(r"DQN \+ prior +-?[\d.]+ \+- [\d.]+", lines[-1].strip())
    assert (tmp_path / "prior.pt").is_file()
