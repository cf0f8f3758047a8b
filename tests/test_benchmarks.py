"""The sweep machinery of ``benchmarks/meta_overhead.py``: its results file, its resume, its counts."""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "meta_overhead.py"


@pytest.fixture(scope="module")
def meta_overhead():
    spec = importlib.util.spec_from_file_location("meta_overhead", _PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def _result(meta_overhead, **changes):
    fields = dict(domain="mazes", steps_per_task=200, gradient_steps=1, env_steps_per_update=2000.0,
                  first_order=False, meta_gradient="auto", repeats=3, env_steps=200_000, updates=100,
                  meta_seconds=19.96, naive_seconds=17.39, meta_update_ms=52.55, naive_update_ms=24.31,
                  ratio_median_of_pairs=1.147905, ratio_fastest_runs=1.147694, naive_update_share=0.14,
                  update_cost_ratio=2.16)
    return meta_overhead.Result(**{**fields, **changes})


def test_results_file_round_trip(meta_overhead, tmp_path):
    path = tmp_path / "sweep.csv"
    assert meta_overhead.read_results(path) == []
    rows = [_result(meta_overhead), _result(meta_overhead, domain="cartpoles", first_order=True, repeats=5)]
    for row in rows:
        meta_overhead.append_result(path, row)
    assert meta_overhead.read_results(path) == rows
    assert path.read_text().count("domain,") == 1  # one header


def test_garbled_results_file_is_refused(meta_overhead, tmp_path):
    path = tmp_path / "sweep.csv"
    meta_overhead.append_result(path, _result(meta_overhead))
    text = path.read_text().replace("mazes,200,1,2000.0", "mazes,two hundred,1,2000.0")
    path.write_text(text)
    with pytest.raises(ValueError, match="sweep.csv is not a results file"):
        meta_overhead.read_results(path)
    path.write_text("domain,steps_per_task\nmazes,200\n")
    with pytest.raises(ValueError, match="sweep.csv is not a results file"):
        meta_overhead.read_results(path)


@pytest.mark.parametrize("text", ["50", "50:0", "a:b", "1:2:3"])
def test_bad_setting_is_refused(meta_overhead, text):
    with pytest.raises(Exception, match="setting"):
        meta_overhead._setting(text)


def test_sweep_counts_and_resume(meta_overhead, tmp_path, monkeypatch, capsys):
    path, figure = tmp_path / "sweep.csv", tmp_path / "sweep.png"
    argv = ["meta_overhead.py", "--domain", "cartpoles", "--settings", "3:2", "--updates", "3", "--repeats", "1",
            "--meta-batch-size", "2", "--csv", str(path), "--plot", str(figure)]
    monkeypatch.setattr(sys, "argv", argv)
    meta_overhead.main()
    [row] = list(csv.DictReader(path.open()))
    # 3 updates at 2 per iteration: 2 iterations of 2 tasks x 3 steps
    assert (row["env_steps"], row["updates"], row["env_steps_per_update"]) == ("12", "4", "3.0")
    assert figure.stat().st_size > 10_000
    capsys.readouterr()
    meta_overhead.main()  # the same command again: nothing is measured, the row stays alone
    assert "is in" in capsys.readouterr().out
    assert len(list(csv.DictReader(path.open()))) == 1
