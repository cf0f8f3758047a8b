"""Statistics of a sweep: the paper's aggregates and, beyond the paper, rliable's robust ones.

The paper (section 5.1) pools all meta-test tasks of all seeds (e.g. 5 x 40 = 200 tasks on CartPoles) and plots the
median and interquartile range at each gradient-step checkpoint; on CoinRun it takes the mean and standard
deviation over runs of the solve ratio (the fraction of test levels solved). Beyond the paper, each task's learning
curve is reduced to its area under the curve (AUC, normalised by the x-range: the average return over meta-testing)
and its final return, and ``rliable`` gives their interquartile mean (IQM) with 95% stratified-bootstrap confidence
intervals and the probability of improvement of OURS over each baseline, P(OURS > baseline).

A sweep ranks methods only once its config's reference gates hold, and its config may name pairs of methods to
compare beside P(OURS > method) (:mod:`~sb3_metashape.experiments.gates`); both are computed with the bootstrap here.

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

__all__ = ["Curves", "collect_curves", "auc", "final_return", "quartiles", "summarize", "describe_interval",
           "separates", "is_beaten", "ours_beats", "rliable_scores", "bootstrap_interval", "probability_of_improvement",
           "value_map_statistics", "one_action_falls", "REFERENCE", "ORACLE", "ONE_ACTION_SHARE"]

#: the method whose improvement over the others is measured
REFERENCE = "ours"
#: the limit of the shaping case, where a domain has one: ``Phi = V*``
ORACLE = "oracle"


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


def rliable_scores(scores: np.ndarray) -> np.ndarray:
    """``(seeds, tasks)`` -> rliable's ``(runs, tasks)`` with the seeds as strata: ``(tasks per seed, seeds)``."""
    return np.ascontiguousarray(scores.T)


def bootstrap_interval(estimates: dict[str, Any], func: Any, reps: int) -> dict[str, dict[str, float]]:
    """``func`` of each named rliable score matrix (or pair of them), with its 95% stratified-bootstrap CI, seeded.

    :param estimates: name -> rliable scores (:func:`rliable_scores`), or a tuple of them for a two-sample ``func``
    :param func: scores -> a 1-element array
    :param reps: bootstrap resamples
    :return: name -> ``{"point", "ci_low", "ci_high"}``
    """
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
    rliable_pairs = {name: (rliable_scores(x), rliable_scores(y)) for name, (x, y) in pairs.items()}
    return bootstrap_interval(rliable_pairs, lambda x, y: np.array([statistic(x, y)]), reps)


def probability_of_improvement(pairs: dict[str, tuple[np.ndarray, np.ndarray]],
                               reps: int) -> dict[str, dict[str, float]]:
    """P(X > Y) with its 95% CI for each ``(X, Y)`` pair of ``(seeds, tasks)`` scores."""
    from rliable import metrics

    return _two_sample(pairs, metrics.probability_of_improvement, reps)


def _share_of_oracle(aucs: dict[str, np.ndarray], reps: int) -> dict[str, dict[str, float]]:
    """IQM AUC of each method over ORACLE's on the same tasks, with its 95% CI: how close it comes to the limit."""
    from rliable import metrics

    pairs = {name: (scores, aucs[ORACLE]) for name, scores in aucs.items() if name != ORACLE}
    return _two_sample(pairs, lambda x, y: metrics.aggregate_iqm(x) / metrics.aggregate_iqm(y), reps)


def summarize(curves: dict[str, Curves], counts: dict[str, dict[str, Any]], config: dict[str, Any]) -> dict[str, Any]:
    """Per method: the paper's aggregate curves, AUC and final-return statistics, IQM with CIs, P(OURS > method) and
    its IQM AUC over ORACLE's where the sweep has ORACLE (``share_of_oracle_auc``, ``None`` otherwise).

    :param curves: each method's curves (all on the same seeds, tasks and checkpoints)
    :param counts: each method's checked counts (``meta_train`` and ``meta_test`` env steps and updates)
    :param config: the sweep's config (``stats.bootstrap_reps``; ``stats.solved_return`` adds the solve ratios)
    :return: ``{"gradient_steps": [...], "reference": "ours", "aggregation": ..., "methods": {name: {...}}}``
    """
    from rliable import metrics

    reps = int(config["stats"]["bootstrap_reps"])
    solved = config["stats"].get("solved_return")
    aucs = {name: auc(c) for name, c in curves.items()}
    finals = {name: final_return(c) for name, c in curves.items()}
    iqm = lambda scores: np.array([metrics.aggregate_iqm(scores)])  # noqa: E731
    iqm_auc = bootstrap_interval({n: rliable_scores(a) for n, a in aucs.items()}, iqm, reps)
    iqm_final = bootstrap_interval({n: rliable_scores(f) for n, f in finals.items()}, iqm, reps)
    improvement: dict[str, dict[str, float]] = {}
    if REFERENCE in curves:
        improvement = probability_of_improvement(
            {n: (aucs[REFERENCE], a) for n, a in aucs.items() if n != REFERENCE}, reps)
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
    first = next(iter(curves.values()))
    return {"gradient_steps": first.gradient_steps.tolist(), "reference": REFERENCE,
            "aggregation": "solve_ratio" if solved is not None else "median_iqr", "methods": methods}


def separates(improvement: dict[str, float]) -> bool:
    """Whether X beats Y: the 95% CI of P(X > Y) lies above 0.5."""
    return improvement["ci_low"] > 0.5


def is_beaten(improvement: dict[str, float]) -> bool:
    """Whether Y beats X: the 95% CI of P(X > Y) lies below 0.5."""
    return improvement["ci_high"] < 0.5


def ours_beats(improvement: dict[str, float] | None) -> bool | None:
    """Whether OURS beats a method: the 95% CI of P(OURS > method) lies above 0.5 (``None``: not measured)."""
    return None if improvement is None else separates(improvement)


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
