"""Reference gates and comparisons: what a sweep's config declares about pairs of methods and learning bars, checked
before any job runs and evaluated on the sweep's curves with the bootstrap of :mod:`~sb3_metashape.experiments.stats`.

A sweep ranks methods only once its config's reference gates hold (:func:`evaluate_gates`): sanity comparisons
(e.g. ORACLE > NO SHAPING on mazes) and learning bars (e.g. NO SHAPING's final return reaches 80% of the maximum on
the median CartPole). A gate is a check that the scale is long enough to tell methods apart, not a claim of the
paper. The config's ``comparisons`` (:func:`evaluate_comparisons`) are claims to test: pairs of methods beside
P(OURS > method), such as OURS + PEARL over PEARL (Figure 4c), whose P(better > than) is reported the same way.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_metashape.experiments.config import ConfigError
from sb3_metashape.experiments.domains import CASES
from sb3_metashape.experiments.stats import (Curves, auc, bootstrap_interval, final_return, is_beaten,
                                            probability_of_improvement, rliable_scores, separates)

__all__ = ["GATE_METRICS", "validate_gates", "validate_comparisons", "case_gates", "case_comparisons",
           "evaluate_gates", "evaluate_comparisons", "can_rank", "spec_methods"]

#: the per-task scores a gate can compare: name -> ``curves -> (seeds, tasks)``
GATE_METRICS = {"auc": auc, "final_return": final_return}


_GATE_KEYS = {"comparison": ("name", "better", "than", "metric"),
              "bar": ("name", "method", "metric", "at_least", "share")}


def _spec_kind(spec: Any, where: str, noun: str, kinds: tuple[str, ...]) -> str:
    if not isinstance(spec, dict):
        raise ConfigError(f"{where}: a {noun} is a mapping, got {spec!r}")
    found = [kind for kind, key in (("comparison", "better"), ("bar", "method")) if key in spec]
    if len(found) != 1 or spec.get("kind", found[0]) != found[0]:  # "kind" is optional: the keys tell it
        raise ConfigError(f"{where}: unknown kind of {noun} {spec!r}: "
                          + ", ".join(f"a {kind} has the keys {list(_GATE_KEYS[kind])}" for kind in kinds))
    if found[0] not in kinds:
        allowed = " or ".join(kinds)
        raise ConfigError(f"{where}: {spec.get('name', spec)!r} is a {found[0]}, not a {allowed}; "
                          + ", ".join(f"a {kind} has the keys {list(_GATE_KEYS[kind])}" for kind in kinds)
                          + " (bars belong in gates)")
    return found[0]


def _validate_specs(specs: Any, where: str, noun: str, kinds: tuple[str, ...]) -> list[dict[str, Any]]:
    """Gate or comparison specs, checked (:func:`validate_gates`), each with its ``kind`` added."""
    if not isinstance(specs, list):
        raise ConfigError(f"{where}: a list of {noun}s, got {specs!r}")
    checked, names, pairs = [], set(), set()
    for spec in specs:
        kind = _spec_kind(spec, where, noun, kinds)
        keys = _GATE_KEYS[kind]
        unknown, missing = sorted(set(spec) - {"kind", *keys}), [key for key in keys if key not in spec]
        if unknown or missing:
            what = f"{kind} gate" if noun == "gate" else noun
            raise ConfigError(f"{where}: the {what} {spec.get('name', spec)!r} has "
                              f"{f'unknown keys {unknown}' if unknown else ''}{' and ' if unknown and missing else ''}"
                              f"{f'no {missing}' if missing else ''}; a {kind} has exactly {list(keys)}")
        name = spec["name"]
        if not isinstance(name, str) or not name or name in names:
            raise ConfigError(f"{where}: {noun} names must be distinct non-empty strings, got {name!r}")
        names.add(name)
        for key in ("better", "than", "method", "metric"):
            if key in keys and (not isinstance(spec[key], str) or not spec[key]):
                raise ConfigError(f"{where}: {noun} {name!r}: {key} must be a name, got {spec[key]!r}")
        if spec["metric"] not in GATE_METRICS:
            raise ConfigError(f"{where}: {noun} {name!r}: unknown metric {spec['metric']!r}; choose from "
                              f"{sorted(GATE_METRICS)}")
        if kind == "comparison":
            pair = (spec["better"], spec["than"], spec["metric"])
            if spec["better"] == spec["than"]:
                raise ConfigError(f"{where}: {noun} {name!r} compares {spec['better']!r} with itself")
            if pair in pairs or (pair[1], pair[0], pair[2]) in pairs:  # P(B > A) = 1 - P(A > B): the same figure
                raise ConfigError(f"{where}: {noun} {name!r} repeats the pair {spec['better']!r} and "
                                  f"{spec['than']!r} on {spec['metric']!r} of an earlier {noun}")
            pairs.add(pair)
        if kind == "bar":
            if isinstance(spec["at_least"], bool) or not isinstance(spec["at_least"], (int, float)):
                raise ConfigError(f"{where}: {noun} {name!r}: at_least must be a number, got {spec['at_least']!r}")
            share = spec["share"]
            if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 < share <= 1:
                raise ConfigError(f"{where}: {noun} {name!r}: share must be in (0, 1], got {share!r}")
        checked.append({**spec, "kind": kind})
    return checked


def validate_gates(specs: Any, where: str = "gates") -> list[dict[str, Any]]:
    """Check a case's gate specs (``[{name, better, than, metric}, {name, method, metric, at_least, share}, ...]``).

    :param specs: the case's list of gates, as in the config
    :param where: what the errors name (e.g. ``gates.shaping``)
    :return: the specs, each with its ``kind`` added
    :raises ConfigError: not a list, a gate of no or both kinds, unknown or missing keys, a method or metric that is
        not a name, an unknown metric, a bad bar or share, a comparison of a method with itself, two gates of one
        name, or two comparisons of one pair (either way round) on one metric
    """
    return _validate_specs(specs, where, "gate", ("comparison", "bar"))


def validate_comparisons(specs: Any, where: str = "comparisons") -> list[dict[str, Any]]:
    """Check a case's comparison specs (``[{name, better, than, metric}, ...]``), as :func:`validate_gates` checks a
    comparison gate.

    :param specs: the case's list of comparisons, as in the config
    :param where: what the errors name (e.g. ``comparisons.shaping``)
    :return: the specs, each with its ``kind`` (``comparison``) added
    :raises ConfigError: what :func:`validate_gates` refuses, and a bar
    """
    return _validate_specs(specs, where, "comparison", ("comparison",))


def _case_specs(config: dict[str, Any], section_name: str, validate: Any) -> dict[str, list[dict[str, Any]]]:
    """Each case's specs in a config section of the form ``{case: [spec, ...]}`` (a case without: ``[]``), checked
    by ``validate``."""
    section = config.get(section_name) or {}
    if not isinstance(section, dict) or set(section) - set(CASES):
        raise ConfigError(f"{section_name}: a mapping from cases {list(CASES)} to lists, got {section!r}")
    return {case: validate(section.get(case, []), f"{section_name}.{case}") for case in CASES}


def case_gates(config: dict[str, Any], case: str) -> list[dict[str, Any]]:
    """The validated gates of ``case`` in a config's ``gates`` section (``{case: [gate, ...]}``; none: ``[]``). A bad
    gate of the other case is refused too.

    :raises ConfigError: a section that is not a mapping of cases, or a bad gate (:func:`validate_gates`)
    """
    return _case_specs(config, "gates", validate_gates)[case]


def case_comparisons(config: dict[str, Any], case: str) -> list[dict[str, Any]]:
    """The validated comparisons of ``case`` in a config's ``comparisons`` section (``{case: [comparison, ...]}``;
    none: ``[]``): pairs of methods whose P(better > than) the report gives beside P(OURS > method), such as the
    paper's claims of Figure 4c and C5. A bad comparison of the other case is refused too.

    :raises ConfigError: a section that is not a mapping of cases, or a bad comparison (:func:`validate_comparisons`)
    """
    return _case_specs(config, "comparisons", validate_comparisons)[case]


def spec_methods(spec: dict[str, Any]) -> tuple[str, ...]:
    """The methods a checked gate or comparison names: ``better`` and ``than``, or a bar's ``method``."""
    return (spec["better"], spec["than"]) if spec["kind"] == "comparison" else (spec["method"],)


def _gate_record(spec: dict[str, Any]) -> dict[str, Any]:
    return {key: spec[key] for key in ("name", "kind", "metric", *_GATE_KEYS[spec["kind"]][1:]) if key in spec}


def _estimate(curves: dict[str, Curves], spec: dict[str, Any],
              reps: int) -> tuple[dict[str, Any], dict[str, float] | None]:
    """A gate's or a comparison's record with its figure (``probability``) and 95% CI, and the estimate itself; where
    a method it names did not run, ``None`` for all three and a ``skipped`` reason in the record."""
    record = _gate_record(spec)
    absent = [name for name in spec_methods(spec) if name not in curves]
    if absent:
        return {**record, "probability": None, "ci": None,
                "skipped": f"{' and '.join(absent)} did not run in this sweep"}, None
    metric = GATE_METRICS[spec["metric"]]
    if spec["kind"] == "comparison":
        pair = (metric(curves[spec["better"]]), metric(curves[spec["than"]]))
        estimate = probability_of_improvement({spec["name"]: pair}, reps)[spec["name"]]
    else:
        bar = float(spec["at_least"])
        estimate = bootstrap_interval({spec["name"]: rliable_scores(metric(curves[spec["method"]]))},
                                      lambda scores: np.array([np.mean(scores >= bar)]), reps)[spec["name"]]
    return {**record, "probability": estimate["point"], "ci": [estimate["ci_low"], estimate["ci_high"]]}, estimate


def evaluate_gates(curves: dict[str, Curves], gate_specs: list[dict[str, Any]],
                   config: dict[str, Any]) -> list[dict[str, Any]]:
    """The reference gates of a sweep, each with its figure, 95% CI and verdict.

    A comparison ``{name, better: A, than: B, metric}`` is P(A > B) on the metric (AUC or final return), computed as
    P(OURS > method) is in :func:`~sb3_metashape.experiments.stats.summarize`; it passes when its 95% CI lies above
    0.5. A bar ``{name, method: M, metric, at_least: X, share: s}`` is the share of M's meta-test tasks (all seeds
    pooled) whose metric is ``>= X``, with a 95% stratified-bootstrap CI (seeds as strata); it passes when the share
    is ``>= s`` (``s = 0.5``: the median task reaches the bar). A gate whose methods did not run in the sweep is
    skipped (``passed: None`` and a ``skipped`` reason); it does not count as passed.

    :param curves: each method's curves
    :param gate_specs: the case's gates (:func:`case_gates`)
    :param config: the sweep's config (``stats.bootstrap_reps``)
    :return: per gate ``name``, ``kind``, ``metric``, ``better`` and ``than`` or ``method``, ``at_least`` and
        ``share``, ``probability`` (P(A > B) or the share), ``ci`` (``[low, high]``) and ``passed``
    :raises ConfigError: a bad gate spec
    """
    reps = int(config["stats"]["bootstrap_reps"])
    records = []
    for spec in validate_gates(gate_specs):
        record, estimate = _estimate(curves, spec, reps)
        if estimate is None:
            passed = None
        elif spec["kind"] == "comparison":
            passed = bool(separates(estimate))
        else:
            passed = bool(estimate["point"] >= spec["share"])
        records.append({**record, "passed": passed})
    return records


def evaluate_comparisons(curves: dict[str, Curves], specs: list[dict[str, Any]],
                         config: dict[str, Any]) -> list[dict[str, Any]]:
    """The config's comparisons of a sweep (:func:`case_comparisons`): P(better > than) on the metric with its 95% CI,
    computed as a comparison gate is, and where the CI puts ``better``.

    :param curves: each method's curves
    :param specs: the case's comparisons
    :param config: the sweep's config (``stats.bootstrap_reps``)
    :return: per comparison ``name``, ``kind``, ``metric``, ``better``, ``than``, ``probability``, ``ci`` and
        ``outcome``: ``"ahead"`` (the CI lies above 0.5), ``"behind"`` (below), ``"tie"`` (it includes 0.5) or, where
        a method did not run, ``None`` with a ``skipped`` reason
    :raises ConfigError: a bad comparison (:func:`validate_comparisons`)
    """
    reps = int(config["stats"]["bootstrap_reps"])
    records = []
    for spec in validate_comparisons(specs):
        record, estimate = _estimate(curves, spec, reps)
        outcome = None
        if estimate is not None:
            outcome = "ahead" if separates(estimate) else "behind" if is_beaten(estimate) else "tie"
        records.append({**record, "outcome": outcome})
    return records


def can_rank(gates: list[dict[str, Any]]) -> bool:
    """Whether a sweep can rank methods: it has at least one gate and every gate passed (a skipped one did not)."""
    return bool(gates) and all(gate["passed"] is True for gate in gates)
