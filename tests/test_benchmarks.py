"""The sweep machinery of ``benchmarks/meta_overhead.py`` (its results file, its resume, its counts) and the summary of
``benchmarks/shaping_overhead.py``."""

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
                  first_order=False, meta_gradient="vmap", repeats=3, updates=100, env_steps_per_update=2000.0,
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
    assert rows[0].job() == meta_overhead.Job("mazes", 200, 1, 10, 200_000, False, "vmap", 3)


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


def test_summary_puts_the_settings_side_by_side(meta_overhead):
    """A row per domain, a column per setting; the target only at Algorithm 1's setting (50:1)."""
    assert meta_overhead.ALGORITHM_1_SETTING == (50, 1) and meta_overhead.DEFAULT_SETTING == (50, 10)
    rows = [_result(meta_overhead, domain="mazes", steps_per_task=50, gradient_steps=1, ratio_median_of_pairs=1.31,
                    ratio_fastest_runs=1.29),
            _result(meta_overhead, domain="mazes", steps_per_task=50, gradient_steps=10, ratio_median_of_pairs=2.2,
                    ratio_fastest_runs=2.25),
            _result(meta_overhead, domain="cartpoles", steps_per_task=50, gradient_steps=1,
                    ratio_median_of_pairs=1.02, ratio_fastest_runs=1.01)]
    table = meta_overhead.summary(rows, [(50, 1), (50, 10)]).splitlines()
    assert table[0] == ("| domain | 50:1 (Algorithm 1): median of pairs / fastest runs | 50:10 (package default): "
                        "median of pairs / fastest runs | target at Algorithm 1's setting (fastest runs) |")
    assert table[2] == "| cartpoles | 1.02x / 1.01x | - | <= 1.05x met |"
    assert table[3] == "| mazes | 1.31x / 1.29x | 2.20x / 2.25x | <= 1.2x missed |"
    assert "target" not in meta_overhead.summary(rows, [(50, 10)])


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


# --- benchmarks/shaping_overhead.py ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def shaping_overhead():
    spec = importlib.util.spec_from_file_location("shaping_overhead", _PATH.with_name("shaping_overhead.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def test_shaping_overhead_summary_is_the_median_of_the_pairs(shaping_overhead):
    run = shaping_overhead.Run
    plain = [run(wall=2.0, cpu=1.0), run(wall=4.0, cpu=2.0), run(wall=1.0, cpu=1.0)]
    shaped = [run(wall=2.2, cpu=1.1, wrapper=0.05), run(wall=4.0, cpu=2.2, wrapper=0.4), run(wall=1.5, cpu=1.2,
                                                                                             wrapper=0.1)]
    summary = shaping_overhead.summarize(plain, shaped, steps=1000)
    assert summary.plain_us_per_step == pytest.approx(1000.0)  # median CPU of the plain runs / steps
    assert summary.wrapper_us_per_step == pytest.approx(100.0)
    assert summary.own_cpu_ratio == pytest.approx(1.1)  # median of 1.05, 1.2, 1.1
    assert summary.wall_ratio == pytest.approx(1.1)  # median of 1.1, 1.0, 1.5


def test_shaping_overhead_runs_and_prints_its_table(shaping_overhead, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["shaping_overhead.py", "--only", "mlp", "--reps", "1", "--mlp-steps", "150"])
    with pytest.raises(SystemExit) as exit_info:
        shaping_overhead.main()
    assert exit_info.value.code in (0, 1)  # 1: a target missed, which a run this short may well do
    [row] = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| mlp |")]
    assert row.startswith("| mlp | 150 | 1 | ") and "<= 1.10x" in row and " us | " in row
