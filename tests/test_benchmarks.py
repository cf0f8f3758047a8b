"""The sweep machinery of ``benchmarks/meta_overhead.py``: its results file, its resume, its counts."""

from __future__ import annotations

import argparse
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
    fields = dict(domain="mazes", steps_per_task=200, gradient_steps=1, meta_batch_size=10, env_steps=200_000,
                  first_order=False, meta_gradient="auto", repeats=3, updates=100, env_steps_per_update=2000.0,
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
    assert rows[0].job() == meta_overhead.Job("mazes", 200, 1, 10, 200_000, False, "auto", 3)


def test_an_empty_results_file_gets_its_header(meta_overhead, tmp_path):
    path = tmp_path / "sweep.csv"
    path.touch()
    assert meta_overhead.read_results(path) == []
    meta_overhead.append_result(path, _result(meta_overhead))
    assert meta_overhead.read_results(path) == [_result(meta_overhead)]


def test_garbled_results_file_is_refused(meta_overhead, tmp_path):
    path = tmp_path / "sweep.csv"
    meta_overhead.append_result(path, _result(meta_overhead))
    text = path.read_text()
    for garbled in (text.replace("mazes,200,1,", "mazes,two hundred,1,"),  # not a number
                    text.replace(",False,", ",no,"),  # a bool neither True nor False
                    text.rsplit(",", 3)[0] + "\n",  # a short row
                    "domain,steps_per_task\nmazes,200\n"):  # missing columns
        path.write_text(garbled)
        with pytest.raises(ValueError, match="sweep.csv is not a results file"):
            meta_overhead.read_results(path)


@pytest.mark.parametrize("text", ["50", "50:0", "a:b", "1:2:3"])
def test_bad_setting_is_refused(meta_overhead, text):
    with pytest.raises(argparse.ArgumentTypeError, match="setting"):
        meta_overhead._setting(text)


def test_sweep_counts_and_resume(meta_overhead, tmp_path, monkeypatch, capsys):
    path, figure = tmp_path / "sweep.csv", tmp_path / "sweep.png"

    def run(settings: list[str], *extra: str) -> list[dict[str, str]]:
        monkeypatch.setattr(sys, "argv", ["meta_overhead.py", "--domain", "cartpoles", "--settings", *settings,
                                          "--updates", "3", "--repeats", "1", "--meta-batch-size", "2", *extra,
                                          "--csv", str(path), "--plot", str(figure)])
        meta_overhead.main()
        return list(csv.DictReader(path.open()))

    [row] = run(["3:2"])
    # 3 updates at 2 per iteration: 2 iterations of 2 tasks x 3 steps
    assert (row["env_steps"], row["updates"], row["env_steps_per_update"]) == ("12", "4", "3.0")
    assert figure.stat().st_size > 10_000
    capsys.readouterr()
    rows = run(["3:2", "3:1"])  # a sweep interrupted after its first setting, resumed: only the second is measured
    assert capsys.readouterr().out.count("is in") == 1
    assert [(r["steps_per_task"], r["gradient_steps"], r["env_steps"]) for r in rows] == [("3", "2", "12"),
                                                                                          ("3", "1", "18")]
    rows = run(["3:2"], "--first-order")  # another job: measured
    assert len(rows) == 3 and rows[-1]["first_order"] == "True"
