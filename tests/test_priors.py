"""The shipped priors (sb3_metashape.priors): each loads, matches its record, and still has its recorded quality."""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sb3_metashape import Prior, PriorFileError, priors
from sb3_metashape.experiments.prior_quality import meta_test_tasks, prior_quality

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = priors.names()


def test_the_package_ships_the_cartpoles_and_maze_priors_and_refuses_unknown_names_with_the_known_ones():
    assert SHIPPED == ["cartpoles-ours", "mazes-ours"]
    with pytest.raises(ValueError, match=r"no shipped prior called 'mazes-nope'.*\['cartpoles-ours', 'mazes-ours'\]"):
        priors.load("mazes-nope")


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_prior_loads_and_matches_its_record_and_the_sweep_records_that_made_it(name):
    record = priors.record(name)
    path = ROOT / "sb3_metashape" / "priors" / f"{name}.pt"
    data = path.read_bytes()
    assert hashlib.sha256(data).hexdigest() == record["sha256"] and len(data) == record["bytes"]
    assert sum(p.stat().st_size for p in path.parent.iterdir()) < 3_000_000  # a few MB at most in all
    prior = priors.load(name)
    assert isinstance(prior, Prior) and np.isfinite(prior(prior.observation_space.sample()[None])).all()
    meta = json.loads((ROOT / record["meta_train_record"]["path"]).read_text())  # the sweep's own records
    assert meta["key"] == record["meta_train_record"]["key"]
    assert meta["weights"]["prior.pt"] == record["sha256"], (
        f"{record['meta_train_record']['path']} names other weights: the sweep rebuilt that meta-training with a "
        f"different result, so ship its new prior.pt and record (docs/prior.md#shipped-priors)")
    assert meta["seed"] == record["split"]["seed"] and meta["method"] == record["method"]
    assert meta["config"]["split"] == {"n_train": record["split"]["n_train"], "n_test": record["split"]["n_test"]}
    quality = json.loads((ROOT / record["quality"]["record"]).read_text())
    assert [row["task_index"] for row in quality["quality"]] == [row["task_index"] for row in record["quality"]["tasks"]]


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_prior_still_reaches_its_recorded_quality_on_held_out_tasks(name):
    """Recomputed on the first two meta-test tasks of its split, which it never trained on; a random network of the
    same architecture does not pass (its Spearman is far below the record's)."""
    record = priors.record(name)
    tasks = meta_test_tasks(record["domain"], record["scale"], seed=record["split"]["seed"], n_tasks=2)
    rows = {row["task_index"]: row for row in record["quality"]["tasks"]}
    assert all(task.index in rows for task in tasks)  # the same held-out tasks as the record's
    for row in prior_quality(priors.load(name), tasks, record["domain"])["tasks"]:
        expected = rows[row["task_index"]]
        assert row["spearman"] == pytest.approx(expected["spearman"], abs=0.02)
        assert row["mae"] == pytest.approx(expected["mae"], rel=0.02)
        assert row["spearman"] > 0.3


def test_a_shipped_prior_that_differs_from_its_record_is_refused(tmp_path, monkeypatch):
    folder = tmp_path / "priors"
    shutil.copytree(ROOT / "sb3_metashape" / "priors", folder, ignore=shutil.ignore_patterns("*.py", "__pycache__"))
    data = bytearray((folder / "cartpoles-ours.pt").read_bytes())
    data[-1] ^= 1
    (folder / "cartpoles-ours.pt").write_bytes(bytes(data))
    monkeypatch.setattr(priors, "_FILES", folder)
    with pytest.raises(PriorFileError, match="its record says"):
        priors.load("cartpoles-ours")
