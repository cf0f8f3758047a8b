"""Reference gates (docs/experiments.md#gates): the comparisons and learning bars a sweep must pass before it ranks
methods, in summary.json and at the top of REPORT.md; and the config's comparisons (docs/experiments.md#comparisons),
P(A > B) for pairs of methods such as the paper's claims without OURS."""

import json

import numpy as np
import pytest
import yaml

from sb3_metashape.experiments import sweep
from sb3_metashape.experiments.config import SCALES, ConfigError, config_path, load_config
from sb3_metashape.experiments.domains import DOMAIN_NAMES, get_domain
from sb3_metashape.experiments.report import render_report
from sb3_metashape.experiments.gates import (can_rank, case_comparisons, case_gates, evaluate_comparisons,
                                            evaluate_gates, validate_comparisons, validate_gates)
from sb3_metashape.experiments.stats import Curves, summarize

CONFIG = {"stats": {"bootstrap_reps": 200}}
STEPS = np.array([0, 10, 20])


def curves(final: np.ndarray) -> Curves:
    """Curves of shape (seeds, tasks, 3) rising linearly from 0 to ``final`` (so AUC = final / 2)."""
    final = np.asarray(final, dtype=float)
    returns = final[..., None] * np.array([0.0, 0.5, 1.0])
    return Curves(STEPS, returns, tuple(range(final.shape[0])), np.arange(final.size).reshape(final.shape))


def comparison(better="a", than="b", metric="auc", name="a_beats_b"):
    return {"name": name, "better": better, "than": than, "metric": metric}


def bar(method="a", at_least=80.0, share=0.5, metric="final_return", name="a_learns"):
    return {"name": name, "method": method, "metric": metric, "at_least": at_least, "share": share}


# --- comparisons ---------------------------------------------------------------------------------------------------
def test_a_comparison_passes_when_a_clearly_beats_b_and_fails_the_other_way():
    rng = np.random.default_rng(0)
    low = rng.uniform(0, 10, size=(3, 6))
    methods = {"a": curves(low + 50), "b": curves(low)}
    (forward,), (reverse,) = (evaluate_gates(methods, [spec], CONFIG) for spec in (comparison(), comparison("b", "a")))
    assert forward["kind"] == "comparison" and (forward["better"], forward["than"]) == ("a", "b")
    assert forward["probability"] == 1.0 and forward["ci"] == [1.0, 1.0] and forward["passed"] is True
    assert reverse["probability"] == 0.0 and reverse["passed"] is False
    assert "skipped" not in forward
    assert evaluate_gates(methods, [{**comparison(), "kind": "comparison"}], CONFIG) == [forward]  # kind: optional


def test_a_comparison_is_computed_as_the_sweeps_probability_of_improvement():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(3, 8)), rng.normal(size=(3, 8))
    methods = {"ours": curves(a + 0.3), "other": curves(b)}
    counts = {"meta_train": None, "meta_test": {"env_steps": [1] * 3, "updates": [1] * 3}}
    improvement = summarize(methods, dict.fromkeys(methods, counts), CONFIG)["methods"]["other"][
        "probability_of_improvement"]
    gate, = evaluate_gates(methods, [comparison("ours", "other")], CONFIG)
    assert gate["probability"] == improvement["point"]
    assert gate["ci"] == [improvement["ci_low"], improvement["ci_high"]]
    assert gate["passed"] is (improvement["ci_low"] > 0.5)


def test_an_overlapping_comparison_fails():
    rng = np.random.default_rng(2)
    methods = {"a": curves(rng.normal(size=(3, 8))), "b": curves(rng.normal(size=(3, 8)))}
    gate, = evaluate_gates(methods, [comparison(metric="final_return")], CONFIG)
    assert gate["ci"][0] <= 0.5 <= gate["ci"][1] and gate["passed"] is False


# --- bars ----------------------------------------------------------------------------------------------------------
def test_a_bar_is_the_pooled_share_of_tasks_reaching_it():
    final = np.array([[100.0, 80.0, 90.0, 10.0], [79.9, 85.0, 120.0, 81.0]])  # 3 of 4 tasks per seed at >= 80
    methods = {"a": curves(final)}
    at, above = evaluate_gates(methods, [bar(share=0.75), bar(share=0.8, name="a_learns_more")], CONFIG)
    assert at["kind"] == "bar" and (at["method"], at["at_least"], at["share"]) == ("a", 80.0, 0.75)
    assert at["probability"] == 0.75 and at["passed"] is True  # 80.0 itself counts
    assert above["probability"] == 0.75 and above["passed"] is False
    assert at["ci"][0] <= 0.75 <= at["ci"][1] and 0.0 <= at["ci"][0] < at["ci"][1] <= 1.0
    auc_bar, = evaluate_gates(methods, [bar(metric="auc", at_least=40.0, share=0.75)], CONFIG)  # AUC = final / 2
    assert auc_bar["probability"] == 0.75 and auc_bar["passed"] is True


def test_a_bar_interval_is_seeded():
    final = np.random.default_rng(3).uniform(0, 100, size=(3, 10))
    first = evaluate_gates({"a": curves(final)}, [bar()], CONFIG)
    np.random.seed(7)
    assert evaluate_gates({"a": curves(final)}, [bar()], CONFIG) == first


# --- skipped and invalid gates -------------------------------------------------------------------------------------
def test_a_gate_of_a_method_that_did_not_run_is_skipped_and_does_not_pass():
    methods = {"a": curves(np.full((1, 2), 100.0))}
    gates = evaluate_gates(methods, [bar(), comparison(better="oracle", than="a", name="oracle_beats_a")], CONFIG)
    assert gates[0]["passed"] is True
    skipped = gates[1]
    assert skipped["passed"] is None and skipped["probability"] is None and skipped["ci"] is None
    assert skipped["skipped"] == "oracle did not run in this sweep"
    assert not can_rank(gates) and can_rank(gates[:1]) and not can_rank([])


@pytest.mark.parametrize("spec, message", [
    ({"name": "x", "metric": "auc"}, "unknown kind of gate"),
    ({**comparison(), "method": "a"}, "unknown kind of gate"),
    ({**bar(), "kind": "comparison"}, "unknown kind of gate"),
    ({**bar(), "kind": "ratio"}, "unknown kind of gate"),
    ({**comparison(), "typo": 1}, r"unknown keys \['typo'\]"),
    ({"name": "x", "better": "a", "metric": "auc"}, r"no \['than'\]"),
    (comparison(metric="median"), "unknown metric 'median'"),
    (comparison(better="a", than="a"), "with itself"),
    (bar(share=1.5), r"share must be in \(0, 1\]"),
    (bar(at_least="high"), "at_least must be a number"),
    ("no_shaping > oracle", "a gate is a mapping"),
])
def test_invalid_gate_specs_are_refused(spec, message):
    with pytest.raises(ConfigError, match=message):
        validate_gates([spec])
    with pytest.raises(ConfigError, match=message):
        evaluate_gates({}, [spec], CONFIG)


def test_invalid_gate_sections_are_refused():
    with pytest.raises(ConfigError, match="distinct"):
        validate_gates([bar(), bar()])
    with pytest.raises(ConfigError, match="mapping from cases"):
        case_gates({"gates": {"shapin": []}}, "shaping")
    with pytest.raises(ConfigError, match=r"gates\.adaptation: the bar gate"):  # the other case's gates too
        case_gates({"gates": {"shaping": [bar()], "adaptation": [{**bar(), "typo": 1}]}}, "shaping")
    assert case_gates({}, "shaping") == [] and case_gates({"gates": {"shaping": [bar()]}}, "adaptation") == []
    config = {"gates": {"shaping": [comparison("oracle", "no_shaping")]}}
    with pytest.raises(ConfigError, match="'oracle', which does not take part in cartpoles/shaping"):
        sweep.check_gates(config, "cartpoles", "shaping")
    assert sweep.check_gates(config, "mazes", "shaping")[0]["kind"] == "comparison"


@pytest.mark.parametrize("domain", DOMAIN_NAMES)
def test_the_packaged_gates_and_comparisons_are_valid(domain):
    for scale in SCALES:
        config = load_config(domain, scale)
        for case in get_domain(domain).cases:
            sweep.check_gates(config, domain, case)
            sweep.check_comparisons(config, domain, case)


# --- the config's comparisons --------------------------------------------------------------------------------------
def mann_whitney(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) by hand: over the pairs of tasks of each seed, 1 where x wins and 1/2 at a tie, averaged over seeds."""
    per_seed = [np.mean((xs[:, None] > ys[None, :]) + 0.5 * (xs[:, None] == ys[None, :])) for xs, ys in zip(x, y)]
    return float(np.mean(per_seed))


def test_a_comparison_gives_p_and_which_side_its_ci_puts_ahead():
    rng = np.random.default_rng(2)
    low, noise = rng.uniform(0, 10, size=(3, 6)), rng.uniform(0, 10, size=(3, 6))
    methods = {"a": curves(low + 50), "b": curves(low), "c": curves(noise)}
    specs = [comparison("a", "c", name="a_beats_c"), comparison("b", "a", name="b_beats_a"),
             comparison("c", "b", name="c_beats_b"),
             comparison("oracle", "b", name="oracle_beats_b")]
    ahead, behind, tie, skipped = evaluate_comparisons(methods, specs, CONFIG)
    assert (ahead["outcome"], ahead["probability"], ahead["ci"]) == ("ahead", 1.0, [1.0, 1.0])
    assert (behind["outcome"], behind["probability"], behind["ci"]) == ("behind", 0.0, [0.0, 0.0])
    assert tie["probability"] == pytest.approx(mann_whitney(noise / 2, low / 2))  # AUC = final / 2
    assert tie["outcome"] == "tie" and tie["ci"][0] < 0.5 < tie["ci"][1]
    assert skipped["outcome"] is None and skipped["probability"] is None
    assert skipped["skipped"] == "oracle did not run in this sweep"
    gate, = evaluate_gates(methods, [specs[2]], CONFIG)  # computed as a comparison gate is
    assert (gate["probability"], gate["ci"]) == (tie["probability"], tie["ci"])
    assert "passed" not in tie


@pytest.mark.parametrize("specs, message", [
    ([{**comparison(), "typo": 1}], r"the comparison 'a_beats_b' has unknown keys \['typo'\]"),
    ([{"name": "x", "better": "a", "metric": "auc"}], r"no \['than'\]"),
    ([comparison(metric="median")], "unknown metric 'median'"),
    ([comparison(better=["a"])], r"better must be a name, got \['a'\]"),
    ([comparison(metric=None)], "metric must be a name, got None"),
    ([comparison(), comparison(better="c")], "names must be distinct"),
    ([comparison(), comparison(name="again")], "'again' repeats the pair 'a' and 'b' on 'auc'"),
    ([comparison(), comparison("b", "a", name="mirror")], "'mirror' repeats the pair 'b' and 'a'"),
])
def test_invalid_comparison_specs_are_refused(specs, message):
    with pytest.raises(ConfigError, match=message):
        case_comparisons({"comparisons": {"shaping": specs}}, "shaping")
    assert len(validate_comparisons([comparison(), comparison(metric="final_return", name="f")])) == 2


def test_comparison_sections_refuse_bars_and_methods_outside_the_sweeps_domain(tmp_path):
    assert case_comparisons({}, "shaping") == []
    with pytest.raises(ConfigError, match=r"comparisons\.adaptation: 'a_learns' is a bar, not a comparison"):
        case_comparisons({"comparisons": {"shaping": [comparison()], "adaptation": [bar()]}}, "shaping")
    with pytest.raises(ConfigError, match="'a_learns' is a bar, not a comparison"):  # before its share is checked
        evaluate_comparisons({"a": curves(np.ones((1, 2)))}, [bar(share=2.0)], CONFIG)
    with pytest.raises(ConfigError, match="mapping from cases"):
        case_comparisons({"comparisons": [comparison()]}, "shaping")
    with pytest.raises(ConfigError, match=r"comparisons\.shaping: comparison 'a_beats_b' compares 'a' with itself"):
        case_comparisons({"comparisons": {"shaping": [comparison("a", "a")]}}, "shaping")
    config = {"comparisons": {"shaping": [comparison("manhattan", "no_shaping", name="manhattan_helps")]}}
    with pytest.raises(ConfigError, match=r"comparisons\.shaping: 'manhattan_helps' names 'manhattan', which does "
                                          "not take part in cartpoles/shaping"):
        sweep.check_comparisons(config, "cartpoles", "shaping")
    assert sweep.check_comparisons(config, "mazes", "shaping")[0]["better"] == "manhattan"
    other_case = {"comparisons": {"adaptation": [comparison("pearl", "no_such_method")]}}
    with pytest.raises(ConfigError, match=r"comparisons\.adaptation: 'a_beats_b' names 'no_such_method'"):
        sweep.check_comparisons(other_case, "mazes", "shaping")  # the other case's comparisons too
    with pytest.raises(ConfigError, match=r"gates\.adaptation: cartpoles-continuous has no adaptation case"):
        sweep.check_gates({"gates": {"adaptation": [bar("ours")]}}, "cartpoles-continuous", "shaping")
    misspelt = tmp_path / "mazes.yaml"  # a misspelt section name is refused, not silently dropped
    misspelt.write_text(config_path("mazes").read_text().replace("  comparisons:", "  comparison:"))
    with pytest.raises(ConfigError, match=r"unknown sections \['comparison'\]"):
        load_config("mazes", "smoke", misspelt)


# --- REPORT.md -----------------------------------------------------------------------------------------------------
def report(gates: list, comparisons: list = ()) -> str:
    methods = {"a": curves(np.full((1, 2), 100.0)), "b": curves(np.zeros((1, 2)))}
    counts = {"meta_train": None, "meta_test": {"env_steps": [1], "updates": [1]}}
    summary = summarize(methods, dict.fromkeys(methods, counts), CONFIG)
    summary["gates"] = evaluate_gates(methods, gates, CONFIG)
    summary["comparisons"] = evaluate_comparisons(methods, list(comparisons), CONFIG)
    summary["can_rank"] = can_rank(summary["gates"])
    summary.update(wall_time_s={"meta_train": 0.0, "meta_test": 1.0}, figures=[],
                   run={"domain": "cartpoles", "case": "shaping", "scale": "small", "seeds": [0],
                        "methods": list(methods), "package_version": "0"})
    return render_report(summary)


def test_report_first_line_when_a_gate_fails():
    text = report([bar("a"), bar("b", name="b_learns")])
    first = text.splitlines()[2]  # after the line of the seeds that are in
    assert first.startswith("**This scale cannot rank methods**") and "`b_learns` (failed)" in first
    assert "a_learns" not in first
    assert "| `b_learns` | share of B's tasks with final return >= 80; passes if >= 0.5 | 0.00 [0.00, 0.00] | " \
           "**fail** |" in text
    assert "| `a_learns` |" in text and "| pass |" in text


def test_report_first_line_when_a_gate_is_skipped():
    first = report([bar("a"), bar("oracle", name="oracle_solves")]).splitlines()[2]
    assert first.startswith("**This scale cannot rank methods**")
    assert "`oracle_solves` (skipped: oracle did not run in this sweep)" in first


def test_report_first_line_when_all_gates_pass():
    text = report([bar("a"), comparison("a", "b")])
    assert text.splitlines()[2].startswith("The references separate: all 2 reference gates")
    assert text.splitlines()[0] == "Seeds 0."  # a summary without coverage (not a sweep's)
    assert ("| `a_beats_b` | P(A > B) on the AUC; passes if its 95% CI lies above 0.5 | 1.00 [1.00, 1.00] "
            "| pass |") in text
    assert text.index("## Reference gates") < text.index("# sb3-metashape: cartpoles") < text.index("## Results")


def test_report_first_line_without_gates():
    text = report([])
    assert text.splitlines()[2] == ("**This scale cannot rank methods**: no reference gates are declared for "
                                    "cartpoles/shaping at scale small (docs/experiments.md#gates).")
    assert "## Reference gates" not in text


def test_report_lists_the_configs_comparisons_with_the_side_ahead():
    text = report([bar("a")], [comparison(), comparison("oracle", "a", name="oracle_beats_a")])
    section = text.split("## The config's comparisons")[1]
    assert "| `a_beats_b`: P(A > B) on the AUC | 1.00 [1.00, 1.00] | A beats B |" in section
    behind = report([bar("a")], [comparison("b", "a", name="b_beats_a")]).split("## The config's comparisons")[1]
    assert "| `b_beats_a`: P(B > A) on the AUC | 0.00 [0.00, 0.00] | A beats B |" in behind
    assert "| `oracle_beats_a`: P(ORACLE > A) on the AUC | - | skipped: oracle did not run in this sweep |" in section
    assert "## The config's comparisons" not in report([bar("a")])


# --- a sweep end to end --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("section, spec", [
    ("gates", bar("oracle", at_least=1.0, name="oracle_solves")),
    ("comparisons", comparison("manhattan", "no_shaping", name="manhattan_helps")),
])
def test_a_sweep_refuses_a_spec_it_could_never_evaluate_before_any_job_runs(tmp_path, section, spec):
    document = yaml.safe_load(config_path("cartpoles").read_text())
    document["smoke"].setdefault(section, {})["shaping"] = [spec]  # ORACLE and MANHATTAN are not on CartPoles
    config = tmp_path / "cartpoles.yaml"
    config.write_text(yaml.safe_dump(document))
    named = spec.get("better", spec.get("method"))
    with pytest.raises(ConfigError, match=rf"{section}\.shaping: '{spec['name']}' names '{named}', which does not "
                                          "take part in cartpoles/shaping"):
        sweep.reproduce("cartpoles", "shaping", "smoke", seeds=[0], methods=["ours", "no_shaping"],
                        out=tmp_path / "sweep", workers=1, progress=False, config_file=config)
    assert not list(tmp_path.glob("sweep/**/*.json"))  # no job ran


def test_a_smoke_sweep_writes_its_gates_and_comparisons(tmp_path):
    config = tmp_path / "cartpoles.yaml"  # the packaged config with one comparison in the shaping case
    config.write_text(config_path("cartpoles").read_text().replace(
        "  comparisons:", "  comparisons:\n    shaping:\n"
        "      - {name: no_shaping_beats_ours, better: no_shaping, than: ours, metric: auc}"))
    out = tmp_path / "sweep"
    summary = sweep.reproduce("cartpoles", "shaping", "smoke", seeds=[0], methods=["ours", "no_shaping"],
                              out=out, workers=1, progress=False, config_file=config)
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["gates"] == summary["gates"] and on_disk["can_rank"] == summary["can_rank"]
    assert on_disk["comparisons"] == summary["comparisons"]
    compared, = summary["comparisons"]  # P(NO SHAPING > OURS) = 1 - P(OURS > NO SHAPING), the table's
    ours_over = summary["methods"]["no_shaping"]["probability_of_improvement"]["point"]
    assert compared["name"] == "no_shaping_beats_ours" and compared["probability"] == pytest.approx(1 - ours_over)
    assert "| `no_shaping_beats_ours`: P(NO SHAPING > OURS) on the AUC |" in (out / "REPORT.md").read_text()
    gate, = summary["gates"]
    assert (gate["name"], gate["kind"], gate["method"], gate["at_least"]) == ("no_shaping_learns", "bar",
                                                                              "no_shaping", 80)
    results = [json.loads(path.read_text()) for path in (out / "seed0/test/shaping/no_shaping").glob("*.json")]
    finals = np.array([result["curve"]["returns"][-1] for result in results])
    assert len(finals) == 2 and gate["probability"] == np.mean(finals >= 80)
    assert gate["passed"] is (gate["probability"] >= 0.5) and summary["can_rank"] is gate["passed"]
    coverage, _, first = (out / "REPORT.md").read_text().splitlines()[:3]
    assert coverage == "**Partial sweep**: seed 0 of the protocol's 0-4 is in; every number below is over it only."
    assert first.startswith("The references separate") if summary["can_rank"] else \
        first.startswith("**This scale cannot rank methods**")
