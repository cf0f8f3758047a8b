"""``REPORT.md``: which seeds are in (a sweep in shards), whether the scale can rank methods (its reference gates),
the summary as a table, how the meta-test agents were set, a plain statement of where OURS does not beat a baseline,
the config's comparisons (pairs beside P(OURS > method), such as OURS + PEARL / MQL over PEARL / MQL in Figure 4c),
what a potential's scale costs (the scaled oracles), and what the meta-learned priors learned (their prior
quality)."""

from __future__ import annotations

from typing import Any

from sb3_metashape.experiments.methods import SCALED_ORACLES
from sb3_metashape.experiments.prior_quality import METRICS
from sb3_metashape.experiments.stats import ONE_ACTION_SHARE, REFERENCE, describe_interval, is_beaten, ours_beats

__all__ = ["LIMITS", "method_label", "render_report", "seeds_text"]

#: methods that are references, not baselines (OURS is not expected to beat them): ``Phi = V*`` at its own scale
#: and at others
LIMITS = frozenset({"oracle", *SCALED_ORACLES})


def _quartile_text(entry: dict[str, Any]) -> str:
    return f"{entry['median']:.2f} [{entry['q25']:.2f}, {entry['q75']:.2f}]"


#: the paper's names where they are not the registry name in capitals
PAPER_NAMES = {"rainbow_naive_averaging": "RAINBOW + NAIVE AVERAGING", "policy_maml": "POLICY-BASED MAML",
               "lirpg_meta": "LIRPG-META", "pearl": "PEARL", "ours_pearl": "OURS + PEARL",
               "mql": "MQL", "ours_mql": "OURS + MQL",
               **{name: f"ORACLE x{scale:g}" for name, scale in SCALED_ORACLES.items()}}


def method_label(name: str) -> str:
    """How reports and figures name a method: ``naive_averaging`` -> ``NAIVE AVERAGING``, as the paper does."""
    return PAPER_NAMES.get(name, name.upper().replace("_", " "))


def _verdicts(methods: dict[str, Any]) -> list[str]:
    """One line per method that OURS does not beat, from P(OURS > method) and its 95% CI."""
    lines = []
    for name, entry in methods.items():
        improvement = entry["probability_of_improvement"]
        if name == REFERENCE or ours_beats(improvement) is not False:
            continue
        p = describe_interval(improvement)
        limit = " (a reference, not a baseline)" if name in LIMITS else ""
        if is_beaten(improvement):
            lines.append(f"- **{method_label(name)}{limit} beats OURS**: P(OURS > {method_label(name)}) = {p}, "
                         "the whole 95% CI lies below 0.5.")
        else:
            lines.append(f"- **OURS does not beat {method_label(name)}**{limit}: P(OURS > {method_label(name)}) = {p}, "
                         "the 95% CI includes 0.5 (no significant difference).")
    return lines


_OUTCOMES = {"ahead": "{better} beats {than}", "behind": "{than} beats {better}", "tie": "no significant difference"}


def _comparisons_text(comparisons: list[dict[str, Any]]) -> list[str]:
    """The config's comparisons, one row each: P(better > than) and which side the CI puts ahead."""
    lines = ["", "## The config's comparisons", "",
             "Pairs of methods declared in the config's `comparisons`, computed as P(OURS > method) is (rliable, 95% "
             "CI). A side is ahead when the whole CI lies on its side of 0.5.", "",
             "| comparison | P(A > B) [95% CI] | result |", "|---|---|---|"]
    for row in comparisons:
        better, than = method_label(row["better"]), method_label(row["than"])
        pair = f"`{row['name']}`: P({better} > {than}) on the {_METRIC_LABELS[row['metric']]}"
        result = (f"skipped: {row['skipped']}" if "skipped" in row
                  else _OUTCOMES[row["outcome"]].format(better=better, than=than))
        lines.append(f"| {pair} | {_record_figure(row)} | {result} |")
    return lines


def seeds_text(seeds: list[int]) -> str:
    """Seeds as ``--seeds`` takes them: ``0-4`` for a run of two or more, else ``0,2``."""
    contiguous = len(seeds) > 1 and list(seeds) == list(range(seeds[0], seeds[-1] + 1))
    return f"{seeds[0]}-{seeds[-1]}" if contiguous else ",".join(map(str, seeds))


def _values(values: list[int]) -> str:
    return str(values[0]) if len(set(values)) == 1 else f"{', '.join(map(str, values))} (by seed)"


def _counts_text(methods: dict[str, Any]) -> list[str]:
    meta = {n: e["counts"]["meta_train"] for n, e in methods.items() if e["counts"]["meta_train"] is not None}
    lines = []
    if meta:
        first = next(iter(meta.values()))
        lines.append(f"- Meta-training: every meta-trained method ({', '.join(method_label(n) for n in meta)}) used "
                     f"{_values(first['env_steps'])} env interactions and {_values(first['updates'])} updates "
                     "per seed.")
    first = next(iter(methods.values()))["counts"]["meta_test"]
    lines.append(f"- Meta-testing: every method took {_values(first['updates'])} gradient steps with "
                 f"{_values(first['env_steps'])} env interactions per seed (all its tasks; checked task by task).")
    return lines


_METRIC_LABELS = {"auc": "AUC", "final_return": "final return"}


def _record_figure(record: dict[str, Any]) -> str:
    """A gate's or a comparison's figure with its 95% CI (``"-"`` where it was skipped)."""
    if "skipped" in record:
        return "-"
    return describe_interval({"point": record["probability"], "ci_low": record["ci"][0], "ci_high": record["ci"][1]})


def _gate_name(gate: dict[str, Any]) -> str:
    return f"`{gate['name']}`"


def _gate_compares(gate: dict[str, Any]) -> str:
    metric = _METRIC_LABELS[gate["metric"]]
    if gate["kind"] == "comparison":
        better, than = method_label(gate["better"]), method_label(gate["than"])
        return f"P({better} > {than}) on the {metric}; passes if its 95% CI lies above 0.5"
    return (f"share of {method_label(gate['method'])}'s tasks with {metric} >= {gate['at_least']:g}; "
            f"passes if >= {gate['share']:g}")


def _gate_result(gate: dict[str, Any]) -> str:
    if gate["passed"] is None:
        return f"skipped: {gate['skipped']}"
    return "pass" if gate["passed"] else "**fail**"


def _verdict_line(summary: dict[str, Any]) -> str:
    """The line after the seeds: whether this scale can rank methods, and if not which gates stop it."""
    gates, run = summary.get("gates") or [], summary["run"]
    where = f"{run['domain']}/{run['case']} at scale {run['scale']}"
    if not gates:
        return (f"**This scale cannot rank methods**: no reference gates are declared for {where} "
                "(docs/experiments.md#gates).")
    if summary.get("can_rank"):
        return (f"The references separate: all {len(gates)} reference gates of {where} passed "
                f"({', '.join(_gate_name(g) for g in gates)}), so its comparisons can rank methods.")
    stopped = [f"{_gate_name(g)} ({'failed' if g['passed'] is False else 'skipped: ' + g['skipped']})"
               for g in gates if g["passed"] is not True]
    return (f"**This scale cannot rank methods**: the reference gate{'s' if len(stopped) > 1 else ''} "
            f"{', '.join(stopped)} of {where} did not pass, so the comparisons below do not rank the methods.")


def _coverage_line(summary: dict[str, Any]) -> str:
    """The report's first line: which seeds are in, and whether the sweep is complete (every protocol seed)."""
    coverage = summary.get("coverage")
    if coverage is None:
        return f"Seeds {seeds_text(summary['run']['seeds'])}."
    seeds = f"seed{'s' if len(coverage['seeds']) > 1 else ''} {seeds_text(coverage['seeds'])}"
    protocol = seeds_text(coverage["protocol_seeds"])
    pending = "; ".join(f"seed {seed}: {entry['recorded']} of {entry['jobs']} jobs recorded"
                        for seed, entry in coverage["incomplete"].items())
    pending = f" Not yet in ({pending})." if pending else ""
    if coverage["complete"]:
        return f"**Complete sweep**: {seeds} are in (the protocol's {protocol}).{pending}"
    return (f"**Partial sweep**: {seeds} of the protocol's {protocol} {'are' if len(coverage['seeds']) > 1 else 'is'} "
            f"in; every number below is over {'these seeds' if len(coverage['seeds']) > 1 else 'it'} only.{pending}")


def _falls_text(falls: dict[str, dict[str, Any]]) -> list[str]:
    """The table of falls to a one-action policy (:func:`~sb3_metashape.experiments.stats.one_action_falls`)."""
    lines = ["", "## Falls to a one-action policy", "",
             f"A task falls where the greedy policy, after doing at least twice as well, takes one action on "
             f"{ONE_ACTION_SHARE:.0%} or more of its evaluation steps (a checkpoint after the first).", "",
             "| method | tasks that fell | at gradient steps (median) |", "|---|---|---|"]
    for name, entry in falls.items():
        when = "-" if not entry["at"] else f"{', '.join(map(str, entry['at']))} ({entry['median_step']:.0f})"
        lines.append(f"| {method_label(name)} | {entry['tasks']} of {entry['n_tasks']} | {when} |")
    return lines


def _machine_text(machine: dict[str, str] | None) -> str:
    """`` (CPU, kernels torch used, torch version)`` of a record's ``machine``; empty for a record without one."""
    if not machine:
        return ""
    return f" ({machine['cpu']}, {machine['cpu_capability']}, torch {machine['torch']})"


def _rebuilds_text(rebuilds: list[dict[str, Any]]) -> list[str]:
    """The meta-trainings that ran again because their artifacts were gone or moved aside, and whether they matched
    their record."""
    lines = ["", "## Meta-trainings run again", "",
             "Their artifacts were gone (another session's clone holds the records only) or moved aside (they were "
             "not the recorded ones), and a job that reads them had to run. The runs are deterministic on one "
             "machine, not across CPUs.", ""]
    for entry in rebuilds:
        for rebuild in entry["rebuilds"]:
            outcome = ("its weights matched that record, so the jobs recorded from the old artifacts stand"
                       if rebuild["weights_matched"] else
                       "its weights differ from that record, so every recorded job that read the old artifacts ran "
                       "again with the new ones: the seed uses one prior")
            lines.append(f"- {method_label(entry['method'])}, seed {entry['seed']}: run again"
                         f"{_machine_text(entry.get('machine'))} after the record of {rebuild['finished_at']} on "
                         f"{rebuild['host']}{_machine_text(rebuild.get('machine'))}; {outcome}.")
    return lines


def _agents_text(run: dict[str, Any]) -> list[str]:
    """How the meta-test agents were set: one setting for all, or each method's own over it."""
    agents = run.get("agents")
    if agents is None:
        return []
    shared = ", ".join(f"{key} {value}" for key, value in agents["shared"].items())
    if run.get("agent_settings") == "shared":
        return ["## Meta-test agents", "", f"One setting for all (`--agent-settings shared`): every method meta-tests "
                f"with `test.agent` ({shared}); no method's own settings apply.", ""]
    lines = ["## Meta-test agents", "", f"Each method at its own settings (`--agent-settings per-method`): "
             f"`test.agent` ({shared}), and over it the settings below, chosen by `sb3-metashape tune --method "
             f"<method> --case {run['case']}` on tasks no seed tests on (docs/tuning.md).", ""]
    if not agents["own"]:
        return [*lines, "No method of this sweep has settings of its own: they all use `test.agent`.", ""]
    lines += ["| method | its own settings |", "|---|---|"]
    lines += [f"| {method_label(name)} | {', '.join(f'{k} {v}' for k, v in own.items())} |"
              for name, own in agents["own"].items()]
    return [*lines, ""]


def _gates_text(summary: dict[str, Any]) -> list[str]:
    """The first line and the table of the reference gates."""
    lines = [_verdict_line(summary), ""]
    gates = summary.get("gates") or []
    if not gates:
        return lines
    lines += ["## Reference gates", "",
              "Sanity references, not claims of the paper: a scale ranks methods only when all of them pass. "
              "Figures are rliable's, with 95% stratified-bootstrap CIs (seeds as strata).", "",
              "| gate | what is compared | figure [95% CI] | result |", "|---|---|---|---|"]
    for gate in gates:
        lines.append(f"| {_gate_name(gate)} | {_gate_compares(gate)} | {_record_figure(gate)} | {_gate_result(gate)} |")
    return lines + [""]


def _prior_quality_text(quality: dict[str, Any]) -> list[str]:
    """The table of the meta-learned priors' quality (:mod:`~sb3_metashape.experiments.prior_quality`)."""
    lines = ["", "## Prior quality: what the meta-learned priors learned", "",
             f"Each seed's meta-learned V_theta on its seed's test tasks against the reference "
             f"({quality['reference']}): Spearman (ranks), Pearson and MAE (scale) over the reference states, and at "
             "the states one step before termination (near end) the mean V_theta, the mean reference and their MAE. "
             "Median [IQR] over the test tasks of all seeds (docs/prior_quality.md).", "",
             f"| method | tasks | {' | '.join(METRICS.values())} |", "|---|---|" + "---|" * len(METRICS)]
    for name, entry in quality["methods"].items():
        summary = entry["summary"]
        cells = ["-" if summary[metric] is None else _quartile_text(summary[metric]) for metric in METRICS]
        lines.append(f"| {method_label(name)} | {summary['n_tasks']} | {' | '.join(cells)} |")
    return lines


def _scale_cost_text(summary: dict[str, Any]) -> list[str]:
    """The oracle at several scales (``Phi = c V*``) beside each meta-learned prior's own scale near the end: what a
    potential's scale alone costs the agent, and where each prior's scale lies on that line."""
    methods, scales = summary["methods"], {"oracle": 1.0, **SCALED_ORACLES}
    lines = ["", "## What a potential's scale costs: Phi = c V*", "",
             "ORACLE x c has V*'s ranks at c times its scale. Each meta-learned prior's scale is its median value at "
             "the states one step before termination over the reference's there (prior quality, below). IQM AUC with "
             "its 95% CI, as in the results.", "",
             "| potential | scale near end | IQM AUC [95% CI] | final return, median [IQR] |", "|---|---|---|---|"]
    rows = [(name, c) for name, c in sorted(scales.items(), key=lambda item: item[1]) if name in methods]
    for name, entry in summary.get("prior_quality", {}).get("methods", {}).items():
        near, reference = (entry["summary"][k] for k in ("near_termination_prior", "near_termination_reference"))
        if name in methods and near is not None and reference is not None and reference["median"]:
            rows.append((name, near["median"] / reference["median"]))
    for name, scale in rows:
        entry = methods[name]
        lines.append(f"| {method_label(name)} | {scale:.2f} | {describe_interval(entry['iqm_auc'])} "
                     f"| {_quartile_text(entry['final_return'])} |")
    return lines


def _share_of_oracle_text(methods: dict[str, Any]) -> list[str]:
    """Each method's IQM AUC over ORACLE's: how close it comes to the limit (shaping with ``Phi = V*``)."""
    lines = ["", "## How close each method comes to the limit: IQM AUC over ORACLE's", "",
             "Each method's IQM AUC divided by ORACLE's (`Phi = V*`) on the same tasks, with its 95% CI (the two "
             "resampled on their own, as for P(OURS > method)). 1 learns as fast as the true values make possible.",
             "",
             "| method | IQM AUC / ORACLE's [95% CI] |", "|---|---|"]
    lines += [f"| {method_label(name)} | {describe_interval(entry['share_of_oracle_auc'])} |"
              for name, entry in methods.items() if entry.get("share_of_oracle_auc")]
    return lines


def render_report(summary: dict[str, Any]) -> str:
    """The Markdown report of a sweep: its first line says which seeds are in and whether the sweep is complete, the
    next whether the scale can rank methods (the gates).

    :param summary: the sweep's summary (``summary.json``)
    """
    methods = summary["methods"]
    run = summary["run"]
    any_entry = next(iter(methods.values()))
    solve_header = " final solve ratio, mean ± std over runs (the paper's statistic on CoinRun) |" \
        if summary["aggregation"] == "solve_ratio" else ""
    lines = [
        _coverage_line(summary), "",
        *_gates_text(summary),
        f"# sb3-metashape: {run['domain']}, {run['case']} (scale {run['scale']})",
        "",
        f"Seeds {run['seeds']}; {any_entry['n_tasks']} meta-test tasks in all "
        f"({any_entry['n_tasks'] // len(run['seeds'])} per seed, split drawn at the start of each seed and shared by "
        f"all methods); package {run['package_version']}. "
        "Curves are on the original (unshaped) return at fixed gradient-step checkpoints "
        f"{summary['gradient_steps'][0]}..{summary['gradient_steps'][-1]}.",
        "",
        "## Counts (the protocol's fairness check passed)",
        "",
        *_counts_text(methods),
        f"- Wall time, summed over jobs: meta-training {summary['wall_time_s']['meta_train']:.0f} s, meta-testing "
        f"{summary['wall_time_s']['meta_test']:.0f} s.",
        "",
        *_agents_text(run),
        "## Results",
        "",
        "AUC is the area under the learning curve divided by its x-range (the average return over meta-testing). "
        "Median [IQR] pool all tasks of all seeds (the paper's statistic on CartPoles and mazes); IQM with 95% "
        "stratified-bootstrap CI and P(OURS > method) with its 95% CI are rliable's, on the AUC.",
        "",
        f"| method |{solve_header} final return, median [IQR] | AUC, median [IQR] | IQM AUC [95% CI] "
        "| P(OURS > method) [95% CI] | OURS beats it |",
        "|---|---|---|---|---|---|" + ("---|" if solve_header else ""),
    ]
    for name, entry in methods.items():
        beats = ours_beats(entry["probability_of_improvement"])
        verdict = "-" if beats is None else ("yes" if beats else "**no**")
        solve = ""
        if solve_header:
            solve = f" {entry['solve_ratio']['mean'][-1]:.3f} ± {entry['solve_ratio']['std'][-1]:.3f} |"
        lines.append(f"| {method_label(name)} |{solve} {_quartile_text(entry['final_return'])} "
                     f"| {_quartile_text(entry['auc'])} | {describe_interval(entry['iqm_auc'])} "
                     f"| {describe_interval(entry['probability_of_improvement'])} | {verdict} |")
    lines += ["", "## Where OURS does not beat a baseline", ""]
    if REFERENCE not in methods:
        lines.append("OURS was not part of this sweep.")
    else:
        verdicts = _verdicts(methods)
        lines += verdicts or ["OURS beats every other method here: the 95% CI of P(OURS > method) lies above 0.5 "
                              "for all of them."]
    if summary.get("comparisons"):
        lines += _comparisons_text(summary["comparisons"])
    falls = {name: entry["one_action_falls"] for name, entry in methods.items() if entry.get("one_action_falls")}
    if falls:
        lines += _falls_text(falls)
    if summary.get("rebuilds"):
        lines += _rebuilds_text(summary["rebuilds"])
    if "figure2" in summary:
        correlation = summary["figure2"]
        lines += ["", "## Figure 2: what is learned", "",
                  f"Spearman correlation of the meta-learned V_theta (OURS) with the true V* over the cells of each "
                  f"test maze: median {correlation['median']:.3f}, mean {correlation['mean']:.3f} over "
                  f"{correlation['n_maps']} test mazes of all seeds."]
    if any(entry.get("share_of_oracle_auc") for entry in methods.values()):
        lines += _share_of_oracle_text(methods)
    if set(SCALED_ORACLES) & set(methods):
        lines += _scale_cost_text(summary)
    if "prior_quality" in summary:
        lines += _prior_quality_text(summary["prior_quality"])
    lines += ["", "## Figures", "", *[f"- `{path}`" for path in summary["figures"]]]
    if run["scale"] == "smoke":
        lines += ["", "*Smoke scale checks the pipeline; its numbers say nothing about the methods.*"]
    return "\n".join(lines) + "\n"
