"""Statistics of a sweep: the paper's aggregates and, beyond the paper, rliable's robust ones.

The paper (section 5.1) pools all meta-test tasks of all seeds (e.g. 5 x 40 = 200 tasks on CartPoles) and plots the
median and interquartile range at each gradient-step checkpoint; on CoinRun it takes the mean and standard
deviation over runs of the solve ratio (the fraction of test levels solved). Beyond the paper, each task's learning
curve is reduced to its area under the curve (AUC, normalised by the x-range: the average return over meta-testing)
and its final return, and ``rliable`` gives their interquartile mean (IQM) with 95% stratified-bootstrap confidence
intervals and the probability of improvement of OURS over each baseline, P(OURS > baseline).

A sweep ranks methods only once its config's reference gates hold (:func:`evaluate_gates`): sanity comparisons
(e.g. ORACLE > NO SHAPING on mazes) and learning bars (e.g. NO SHAPING's final return reaches 80% of the maximum on
the median CartPole), computed with the same seeded stratified bootstrap. A gate is a check that the scale is long
enough to tell methods apart, not a claim of the paper.

For rliable a method's scores are a matrix of shape ``(tasks per seed, seeds)``: the seeds are the strata (each
seed has its own split, so the bootstrap resamples the tasks of a seed among themselves), and P(X > Y) is the
Mann-Whitney probability over the tasks of a seed, averaged over seeds.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import integrate

from sb3_metashape.experiments.config import ConfigError
from sb3_metashape.experiments.domains import CASES

__all__ = ["Curves", "collect_curves", "auc", "final_return", "quartiles", "summarize", "describe_interval",
           "separates", "is_beaten", "ours_beats", "case_gates", "validate_gates", "evaluate_gates", "can_rank",
           "value_map_statistics", "one_action_falls", "REFERENCE", "ORACLE", "COMBINATIONS", "GATE_METRICS",
           "ONE_ACTION_SHARE"]

#: the method whose improvement over the others is measured
REFERENCE = "ours"
#: the limit of the shaping case, where a domain has one: ``Phi = V*``
ORACLE = "oracle"
#: OURS combined with a context method, and that method alone: the paper's Figure 4c claims each combination beats it
COMBINATIONS = {"ours_pearl": "pearl", "ours_mql": "mql"}


@dataclass(frozen=True)
class Curves:
    """One method's meta-test learning curves, on the original return.

    :param gradient_steps: the checkpoints (x-axis)
    :param returns: shape ``(seeds, tasks per seed, checkpoints)``
    :param seeds: the seeds (first axis)
    :param task_indices: shape ``(seeds, tasks per seed)``, the task of each curve
    """

    gradient_steps: np.ndarray
    returns: np.ndarray
    seeds: tuple[int, ...]
    task_indices: np.ndarray

    @property
    def pooled(self) -> np.ndarray:
        """All tasks of all seeds, shape ``(seeds * tasks, checkpoints)``."""
        return self.returns.reshape(-1, self.returns.shape[-1])


def collect_curves(results: list[dict[str, Any]], splits: dict[int, tuple[int, ...]]) -> Curves:
    """Arrange one method's meta-test results by seed and task (the split's order).

    :param results: the method's meta-test result records
    :param splits: the meta-test task indices of each seed
    :raises ValueError: a task of a split without a result, or curves on other checkpoints
    """
    by_task = {(r["seed"], r["task_index"]): r for r in results}
    seeds = tuple(sorted(splits))
    missing = [(s, t) for s in seeds for t in splits[s] if (s, t) not in by_task]
    if missing:
        raise ValueError(f"no result for (seed, task) {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    steps = by_task[(seeds[0], splits[seeds[0]][0])]["curve"]["gradient_steps"]
    returns = np.empty((len(seeds), len(splits[seeds[0]]), len(steps)))
    for i, seed in enumerate(seeds):
        for j, task in enumerate(splits[seed]):
            curve = by_task[(seed, task)]["curve"]
            if curve["gradient_steps"] != steps:
                raise ValueError(f"{by_task[(seed, task)]['job']}: checkpoints {curve['gradient_steps']} != {steps}")
            returns[i, j] = curve["returns"]
    return Curves(np.asarray(steps), returns, seeds, np.asarray([splits[s] for s in seeds]))


def auc(curves: Curves) -> np.ndarray:
    """Area under each learning curve (trapezoids over gradient steps) divided by the x-range: ``(seeds, tasks)``."""
    x = curves.gradient_steps
    if len(x) < 2:
        return curves.returns[..., 0]
    return integrate.trapezoid(curves.returns, x, axis=-1) / float(x[-1] - x[0])


def final_return(curves: Curves) -> np.ndarray:
    """The return at the last checkpoint of each learning curve: ``(seeds, tasks)``."""
    return curves.returns[..., -1]


#: the per-task scores a gate can compare: name -> ``curves -> (seeds, tasks)``
GATE_METRICS = {"auc": auc, "final_return": final_return}


def quartiles(values: np.ndarray, axis: int | None = None) -> dict[str, Any]:
    """``median``, ``q25`` and ``q75`` of ``values`` (along ``axis``; all: ``None``), rounded to 6 decimals."""
    q25, median, q75 = np.percentile(values, [25, 50, 75], axis=axis)
    return {"median": _list(median), "q25": _list(q25), "q75": _list(q75)}


def _list(value: np.ndarray | float) -> Any:
    return np.asarray(value, dtype=float).round(6).tolist()


def _interval(point: Any, interval: np.ndarray) -> dict[str, float]:
    return {"point": round(float(np.asarray(point).reshape(-1)[0]), 6),
            "ci_low": round(float(interval[0].reshape(-1)[0]), 6),
            "ci_high": round(float(interval[1].reshape(-1)[0]), 6)}


def _rliable_scores(scores: np.ndarray) -> np.ndarray:
    """``(seeds, tasks)`` -> rliable's ``(runs, tasks)`` with the seeds as strata: ``(tasks per seed, seeds)``."""
    return np.ascontiguousarray(scores.T)


def _bootstrap(estimates: dict[str, Any], func: Any, reps: int) -> dict[str, dict[str, float]]:
    from rliable import library as rly

    intervals = {}
    outside = np.random.get_state()
    try:
        for name, scores in estimates.items():  # a fresh generator each: a method's CI does not depend on the others
            # rliable's StratifiedBootstrap draws its resamples from numpy's global generator (np.random.choice in
            # update_indices) and ignores random_state, so that generator is seeded here, and restored after
            np.random.seed(0)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # arch: RandomState is deprecated in favour of Generator
                point, interval = rly.get_interval_estimates({name: scores}, func, reps=reps,
                                                             random_state=np.random.RandomState(0))
            intervals[name] = _interval(point[name], interval[name])
    finally:
        np.random.set_state(outside)
    return intervals


def _two_sample(pairs: dict[str, tuple[np.ndarray, np.ndarray]], statistic: Any,
                reps: int) -> dict[str, dict[str, float]]:
    """``statistic(X, Y)`` with its 95% CI for each ``(X, Y)`` pair of ``(seeds, tasks)`` scores, X and Y each
    resampled on its own (rliable's stratified independent bootstrap, seeds as strata)."""
    rliable_pairs = {name: (_rliable_scores(x), _rliable_scores(y)) for name, (x, y) in pairs.items()}
    return _bootstrap(rliable_pairs, lambda x, y: np.array([statistic(x, y)]), reps)


def _improvement(pairs: dict[str, tuple[np.ndarray, np.ndarray]], reps: int) -> dict[str, dict[str, float]]:
    """P(X > Y) with its 95% CI for each ``(X, Y)`` pair of ``(seeds, tasks)`` scores."""
    from rliable import metrics

    return _two_sample(pairs, metrics.probability_of_improvement, reps)


def _share_of_oracle(aucs: dict[str, np.ndarray], reps: int) -> dict[str, dict[str, float]]:
    """IQM AUC of each method over ORACLE's on the same tasks, with its 95% CI: how close it comes to the limit."""
    from rliable import metrics

    pairs = {name: (scores, aucs[ORACLE]) for name, scores in aucs.items() if name != ORACLE}
    return _two_sample(pairs, lambda x, y: metrics.aggregate_iqm(x) / metrics.aggregate_iqm(y), reps)


def summarize(curves: dict[str, Curves], counts: dict[str, dict[str, Any]], config: dict[str, Any]) -> dict[str, Any]:
    """Per method: the paper's aggregate curves, AUC and final-return statistics, IQM with CIs, P(OURS > method),
    its IQM AUC over ORACLE's where the sweep has ORACLE (``share_of_oracle_auc``, ``None`` otherwise); and for each of
    :data:`COMBINATIONS` in the sweep with its method, P(OURS + X > X).

    :param curves: each method's curves (all on the same seeds, tasks and checkpoints)
    :param counts: each method's checked counts (``meta_train`` and ``meta_test`` env steps and updates)
    :param config: the sweep's config (``stats.bootstrap_reps``; ``stats.solved_return`` adds CoinRun's solve ratios)
    :return: ``{"gradient_steps": [...], "reference": "ours", "methods": {name: {...}}, "combinations": [...]}``,
        each combination ``{"method", "over", "probability_of_improvement"}`` (on the AUC)
    """
    from rliable import metrics

    reps = int(config["stats"]["bootstrap_reps"])
    solved = config["stats"].get("solved_return")
    aucs = {name: auc(c) for name, c in curves.items()}
    finals = {name: final_return(c) for name, c in curves.items()}
    iqm = lambda scores: np.array([metrics.aggregate_iqm(scores)])  # noqa: E731
    iqm_auc = _bootstrap({n: _rliable_scores(a) for n, a in aucs.items()}, iqm, reps)
    iqm_final = _bootstrap({n: _rliable_scores(f) for n, f in finals.items()}, iqm, reps)
    improvement: dict[str, dict[str, float]] = {}
    if REFERENCE in curves:
        improvement = _improvement({n: (aucs[REFERENCE], a) for n, a in aucs.items() if n != REFERENCE}, reps)
    share_of_oracle: dict[str, dict[str, float]] = {}
    if ORACLE in curves and iqm_auc[ORACLE]["point"] > 0:
        share_of_oracle = _share_of_oracle(aucs, reps)
    methods = {}
    for name, c in curves.items():
        entry: dict[str, Any] = {
            "curve": quartiles(c.pooled, axis=0),
            "mean_curve": {"mean": _list(c.pooled.mean(axis=0)), "std": _list(c.pooled.std(axis=0))},
            "auc": {**quartiles(aucs[name]), "mean": _list(aucs[name].mean())},
            "final_return": {**quartiles(finals[name]), "mean": _list(finals[name].mean())},
            "iqm_auc": iqm_auc[name],
            "iqm_final_return": iqm_final[name],
            "probability_of_improvement": improvement.get(name),
            "share_of_oracle_auc": share_of_oracle.get(name),
            "counts": counts[name],
            "n_seeds": len(c.seeds),
            "n_tasks": int(c.pooled.shape[0]),
        }
        if solved is not None:
            ratios = (c.returns >= solved).mean(axis=1)  # per seed: the fraction of test levels solved
            entry["solve_ratio"] = {"mean": _list(ratios.mean(axis=0)), "std": _list(ratios.std(axis=0))}
        methods[name] = entry
    pairs = {combined: (aucs[combined], aucs[alone]) for combined, alone in COMBINATIONS.items()
             if combined in curves and alone in curves}
    combinations = [{"method": combined, "over": COMBINATIONS[combined], "probability_of_improvement": p}
                    for combined, p in _improvement(pairs, reps).items()]
    first = next(iter(curves.values()))
    return {"gradient_steps": first.gradient_steps.tolist(), "reference": REFERENCE,
            "aggregation": "solve_ratio" if solved is not None else "median_iqr", "methods": methods,
            "combinations": combinations}


def separates(improvement: dict[str, float]) -> bool:
    """Whether X beats Y: the 95% CI of P(X > Y) lies above 0.5."""
    return improvement["ci_low"] > 0.5


def is_beaten(improvement: dict[str, float]) -> bool:
    """Whether Y beats X: the 95% CI of P(X > Y) lies below 0.5."""
    return improvement["ci_high"] < 0.5


def ours_beats(improvement: dict[str, float] | None) -> bool | None:
    """Whether OURS beats a method: the 95% CI of P(OURS > method) lies above 0.5 (``None``: not measured)."""
    return None if improvement is None else separates(improvement)


# --- reference gates ---------------------------------------------------------------------------------------------
_GATE_KEYS = {"comparison": ("name", "better", "than", "metric"),
              "bar": ("name", "method", "metric", "at_least", "share")}


def _gate_kind(spec: Any, where: str) -> str:
    if not isinstance(spec, dict):
        raise ConfigError(f"{where}: a gate is a mapping, got {spec!r}")
    kinds = [kind for kind, key in (("comparison", "better"), ("bar", "method")) if key in spec]
    if len(kinds) != 1 or spec.get("kind", kinds[0]) != kinds[0]:  # "kind" is optional: the keys tell it
        raise ConfigError(f"{where}: unknown kind of gate {spec!r}: a comparison has the keys "
                          f"{list(_GATE_KEYS['comparison'])}, a bar {list(_GATE_KEYS['bar'])}")
    return kinds[0]


def validate_gates(specs: Any, where: str = "gates") -> list[dict[str, Any]]:
    """Check a case's gate specs (``[{name, better, than, metric}, {name, method, metric, at_least, share}, ...]``).

    :param specs: the case's list of gates, as in the config
    :param where: what the errors name (e.g. ``gates.shaping``)
    :return: the specs, each with its ``kind`` added
    :raises ConfigError: not a list, a gate of no or both kinds, unknown or missing keys, an unknown metric, a bad
        bar or share, a comparison of a method with itself, or two gates of one name
    """
    if not isinstance(specs, list):
        raise ConfigError(f"{where}: a list of gates, got {specs!r}")
    checked, names = [], set()
    for spec in specs:
        kind = _gate_kind(spec, where)
        keys = _GATE_KEYS[kind]
        unknown, missing = sorted(set(spec) - {"kind", *keys}), [key for key in keys if key not in spec]
        if unknown or missing:
            raise ConfigError(f"{where}: the {kind} gate {spec.get('name', spec)!r} has "
                              f"{f'unknown keys {unknown}' if unknown else ''}{' and ' if unknown and missing else ''}"
                              f"{f'no {missing}' if missing else ''}; a {kind} has exactly {list(keys)}")
        name = spec["name"]
        if not isinstance(name, str) or not name or name in names:
            raise ConfigError(f"{where}: gate names must be distinct non-empty strings, got {name!r}")
        names.add(name)
        if spec["metric"] not in GATE_METRICS:
            raise ConfigError(f"{where}: gate {name!r}: unknown metric {spec['metric']!r}; choose from "
                              f"{sorted(GATE_METRICS)}")
        if kind == "comparison" and spec["better"] == spec["than"]:
            raise ConfigError(f"{where}: gate {name!r} compares {spec['better']!r} with itself")
        if kind == "bar":
            if isinstance(spec["at_least"], bool) or not isinstance(spec["at_least"], (int, float)):
                raise ConfigError(f"{where}: gate {name!r}: at_least must be a number, got {spec['at_least']!r}")
            share = spec["share"]
            if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 < share <= 1:
                raise ConfigError(f"{where}: gate {name!r}: share must be in (0, 1], got {share!r}")
        checked.append({**spec, "kind": kind})
    return checked


def case_gates(config: dict[str, Any], case: str) -> list[dict[str, Any]]:
    """The validated gates of ``case`` in a config's ``gates`` section (``{case: [gate, ...]}``; none: ``[]``).

    :raises ConfigError: a section that is not a mapping of cases, or a bad gate (:func:`validate_gates`)
    """
    section = config.get("gates") or {}
    if not isinstance(section, dict) or set(section) - set(CASES):
        raise ConfigError(f"gates: a mapping from cases {list(CASES)} to lists of gates, got {section!r}")
    for other, specs in section.items():  # a bad gate of the other case is refused too
        validate_gates(specs, f"gates.{other}")
    return validate_gates(section.get(case, []), f"gates.{case}")


def _gate_record(spec: dict[str, Any]) -> dict[str, Any]:
    return {key: spec[key] for key in ("name", "kind", "metric", *_GATE_KEYS[spec["kind"]][1:]) if key in spec}


def evaluate_gates(curves: dict[str, Curves], gate_specs: list[dict[str, Any]],
                   config: dict[str, Any]) -> list[dict[str, Any]]:
    """The reference gates of a sweep, each with its figure, 95% CI and verdict.

    A comparison ``{name, better: A, than: B, metric}`` is P(A > B) on the metric (AUC or final return), computed as
    P(OURS > method) is in :func:`summarize`; it passes when its 95% CI lies above 0.5. A bar ``{name, method: M,
    metric, at_least: X, share: s}`` is the share of M's meta-test tasks (all seeds pooled) whose metric is ``>= X``,
    with a 95% stratified-bootstrap CI (seeds as strata); it passes when the share is ``>= s`` (``s = 0.5``: the
    median task reaches the bar). A gate whose methods did not run in the sweep is skipped (``passed: None`` and a
    ``skipped`` reason); it does not count as passed.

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
        record = _gate_record(spec)
        needed = [spec["better"], spec["than"]] if spec["kind"] == "comparison" else [spec["method"]]
        absent = [name for name in needed if name not in curves]
        if absent:
            records.append({**record, "probability": None, "ci": None, "passed": None,
                            "skipped": f"{' and '.join(absent)} did not run in this sweep"})
            continue
        metric = GATE_METRICS[spec["metric"]]
        if spec["kind"] == "comparison":
            estimate = _improvement({spec["name"]: (metric(curves[spec["better"]]), metric(curves[spec["than"]]))},
                                    reps)[spec["name"]]
            passed = separates(estimate)
        else:
            bar = float(spec["at_least"])
            estimate = _bootstrap({spec["name"]: _rliable_scores(metric(curves[spec["method"]]))},
                                  lambda scores: np.array([np.mean(scores >= bar)]), reps)[spec["name"]]
            passed = estimate["point"] >= spec["share"]
        records.append({**record, "probability": estimate["point"], "ci": [estimate["ci_low"], estimate["ci_high"]],
                        "passed": bool(passed)})
    return records


def can_rank(gates: list[dict[str, Any]]) -> bool:
    """Whether a sweep can rank methods: it has at least one gate and every gate passed (a skipped one did not)."""
    return bool(gates) and all(gate["passed"] is True for gate in gates)


#: a greedy policy that takes one action on this share of its evaluation steps or more is a one-action policy
ONE_ACTION_SHARE = 0.99


def one_action_falls(results: list[dict[str, Any]]) -> dict[str, Any] | None:
    """How often a method's greedy policy fell to a one-action policy after doing better (the shaped DQN of
    docs/results/cartpoles_shaping_ablation): a task falls at the first checkpoint after the first at which the
    policy took one action on :data:`ONE_ACTION_SHARE` of its evaluation steps or more with a return at most half the
    best return before it.

    :param results: the method's meta-test records (their curves' ``top_action_share``)
    :return: ``tasks`` (how many fell), ``n_tasks``, ``at`` (the gradient step of each fall) and ``median_step``;
        ``None`` where no record has action shares (continuous actions)
    """
    falls, n_tasks = [], 0
    for result in results:
        curve = result["curve"]
        shares = curve.get("top_action_share")
        if shares is None:
            continue
        n_tasks += 1
        returns, steps = curve["returns"], curve["gradient_steps"]
        falls += [next((steps[t] for t in range(1, len(steps))
                        if shares[t] >= ONE_ACTION_SHARE and 2 * returns[t] <= max(returns[:t])), None)]
    if not n_tasks:
        return None
    at = sorted(step for step in falls if step is not None)
    return {"tasks": len(at), "n_tasks": n_tasks, "at": at, "median_step": float(np.median(at)) if at else None}


def describe_interval(estimate: dict[str, float] | None, digits: int = 2) -> str:
    """``"0.62 [0.51, 0.73]"`` for a point estimate and its CI (``"-"`` for none)."""
    if estimate is None:
        return "-"
    return f"{estimate['point']:.{digits}f} [{estimate['ci_low']:.{digits}f}, {estimate['ci_high']:.{digits}f}]"


def value_map_statistics(quality: dict[str, Any]) -> dict[str, Any] | None:
    """Figure 2's numbers: the Spearman correlation of OURS' ``V_theta`` with ``V*`` over the test mazes of every
    seed, each with its own seed's prior, pooled over seeds.

    :param quality: OURS' entry of the sweep's prior quality
        (:func:`~sb3_metashape.experiments.prior_quality.sweep_prior_quality`: ``tasks``, each with its ``seed``, and
        ``summary``)
    :return: ``median``, ``mean``, ``n_maps`` and ``prior_seed`` (the first seed: the figure draws its prior on its
        first test maze); ``None`` where no maze gives a correlation
    """
    spearman = quality["summary"]["spearman"]
    if spearman is None:
        return None
    return {"median": spearman["median"], "mean": spearman["mean"], "n_maps": spearman["n"],
            "prior_seed": quality["tasks"][0]["seed"]}
