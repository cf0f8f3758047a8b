"""Tuning the meta-test agents by a small grid search, never on a meta-test task: the shared ``test.agent`` (NO SHAPING
on meta-training tasks), or each method's own settings (on held-out tasks).

In the shared protocol every method meta-tests with the same ``test.agent`` settings, chosen once per domain before
any method is compared. :func:`tune` is what ``sb3-metashape tune`` runs:

1. the candidates are the product of the config's ``tune.grid``, each merged over ``test.agent``;
2. each candidate learns, with NO SHAPING (the domain's stock agent on the raw task: DQN, DDPG on continuous
   CartPoles), the first ``tune.tasks_per_seed`` meta-training tasks of each seed's split (the split the sweep
   draws; a task that is a meta-test task of any seed 0-4 or of a tuning seed is skipped), over the tuning horizon
   (``tune.total_gradient_steps`` and ``tune.eval_interval``, else ``test``'s);
3. the candidates are ranked by the mean over those tasks of the AUC of the original return (the sweep's own
   metric, :func:`~sb3_metashape.experiments.stats.auc`), ties broken by the mean final return.

The jobs are the runner's (:class:`~sb3_metashape.experiments.runner.Job`, one per candidate, seed and task, under
``candidates/<id>/``), so tuning runs on the same backends and resumes the same way. Outputs under ``out``:
``tuning.json`` (every candidate), ``TUNING.md`` (the ranked table) and ``tuning_curves.png``
(:mod:`~sb3_metashape.experiments.tuning_report`). The chosen values are copied into the config's ``test.agent`` by
hand, with a comment naming the table.

The adaptation agents (:mod:`~sb3_metashape.experiments.methods`) read the same ``test.agent`` block, so one tuning
per domain sets the agent of both cases.

A method's own meta-test settings are tuned by the same procedure with ``method`` and ``case``
(``sb3-metashape tune --method --case``): the grid is ``tune.methods.<method>.grid``, else ``tune.grid``, merged over
the method's entry of the case: ``test.shaping_agents.<method>`` (the stock agent's settings over ``test.agent``, so
that each method meta-tests at its best) or ``test.method_agents.<method>`` (its adaptation agent's arguments, e.g.
the step size of POLICY-BASED MAML's policy-gradient steps, which DQN's settings do not give). A setting every method
shares (:data:`~sb3_metashape.experiments.methods.SHARED_AGENT_SETTINGS`) is refused. Each seed meta-trains the method
once (a runner meta-train job, shared by the candidates; with ``meta_out``, the sweep's own meta-training folder, so
the sweep reuses it), and each candidate meta-tests it in ``case`` on tasks held out from the seed's meta-training and
from every seed's meta-testing, over the sweep's horizon (``test``'s, since the settings are chosen for the horizon
they meta-test at).
"""

from __future__ import annotations

import hashlib
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np

from sb3_metashape.experiments import stats
from sb3_metashape.experiments.config import ConfigError, load_config, merge
from sb3_metashape.experiments.domains import CASES, get_domain
from sb3_metashape.experiments.methods import OWN_AGENT_SECTIONS, agent_arguments, get_method, method_meta_settings
from sb3_metashape.experiments.report import seeds_text
from sb3_metashape.experiments.backends import make_backend
from sb3_metashape.experiments.runner import META_TEST, META_TRAIN, Job, check_method_agents, check_method_meta
from sb3_metashape.experiments.scheduler import run_jobs
from sb3_metashape.experiments.tuning_report import (FIGURE_FILE, TABLE_FILE, TUNING_FILE, render_tuning,
                                                    show_value, tuning_curves)
from sb3_metashape.common.files import atomic_write_text
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.version import __version__

__all__ = ["CASE", "METHOD", "SWEEP_SEEDS", "Candidate", "expand_grid", "plan_tuning", "rank", "tune",
           "reaches_fraction"]

#: tuning meta-tests this method in this case: the domain's stock agent on the raw task
METHOD = "no_shaping"
CASE = "shaping"
#: the seeds whose meta-test tasks tuning never uses (the sweep's default seeds), besides the tuning seeds' own
SWEEP_SEEDS = tuple(range(5))
#: how far from its first to its final value a curve has risen at the step TUNING.md reports (to set horizons)
PLATEAU_FRACTION = 0.8
_HORIZON = ("total_gradient_steps", "eval_interval", "n_eval_episodes")
_KEYS = frozenset({"grid", "methods", "seeds", "tasks_per_seed", *_HORIZON})
#: a grid key ``meta.<setting>`` tunes the method's own meta-training setting (``method_meta.<method>``)
META_PREFIX = "meta."


class Candidate:
    """One setting of the grid: the values it sets (``overrides``) and the config its jobs run with.

    :param overrides: the grid's values of this candidate, merged over ``test.agent`` (the shared mode) or over
        ``method``'s own settings of ``case`` (``test.shaping_agents.<method>``, ``test.method_agents.<method>``;
        those of a key ``meta.<setting>`` over its own meta-training settings, ``method_meta.<method>``)
    :param config: the resolved config (the candidate's settings and horizon)
    :param method: the method whose meta-test settings are tuned
    :param case: the case of ``method``'s own settings; ``None``: the shared ``test.agent``
    """

    def __init__(self, overrides: dict[str, Any], config: dict[str, Any], method: str = METHOD,
                 case: str | None = None) -> None:
        self.overrides = overrides
        self.config = config
        self.method = method
        self.case = case
        test = {key: value for key, value in config["test"].items() if key not in OWN_AGENT_SECTIONS.values()}
        inputs: dict[str, Any] = test
        if case is not None:  # of the methods' own settings only this method's entry, as in a job's key
            inputs = {"method": method, "test": {**test, OWN_AGENT_SECTIONS[case]: {method: self.settings}}}
            if case != "adaptation":
                inputs["case"] = case
            if self.meta_settings:
                inputs["method_meta"] = self.meta_settings
        digest = hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()
        self.id = digest[:10]  # its folder, candidates/<id>: the same settings and horizon give the same jobs

    @property
    def settings_key(self) -> str:
        """Where the tuned settings go in the config."""
        return "test.agent" if self.case is None else f"test.{OWN_AGENT_SECTIONS[self.case]}.{self.method}"

    @property
    def settings(self) -> dict[str, Any]:
        """The candidate's whole block at :attr:`settings_key`."""
        test = self.config["test"]
        return test["agent"] if self.case is None else test[OWN_AGENT_SECTIONS[self.case]][self.method]

    @property
    def meta_key(self) -> str | None:
        """Where the tuned meta-training settings go (``None``: a method that does not meta-train)."""
        artifact = get_method(self.method).artifact_key
        return None if artifact is None else f"method_meta.{artifact}"

    @property
    def meta_settings(self) -> dict[str, Any]:
        """The candidate's own meta-training settings (over ``meta``; empty when it has none)."""
        artifact = get_method(self.method).artifact_key
        return dict((self.config.get("method_meta") or {}).get(artifact, {})) if artifact else {}

    @property
    def prefix(self) -> str:
        return f"candidates/{self.id}"


def expand_grid(grid: dict[str, list[Any]], name: str = "tune.grid") -> list[dict[str, Any]]:
    """The grid's product, the first key varying slowest. A key ``a+b`` sets ``a`` and ``b`` together: each of its
    values is a list of one value per name, e.g. ``train_freq+gradient_steps: [[4, 1], [1, 1]]``.

    :param grid: setting (or ``+``-joined settings) -> its values
    :param name: where the grid is in the config (for the errors)
    :raises ConfigError: an empty grid, a setting without values, a ``+`` value of the wrong length
    """
    if not isinstance(grid, dict) or not grid:
        raise ConfigError(f"{name} must map settings to lists of values")
    axes = []
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{name}.{key}: needs a non-empty list of values")
        names = key.split("+")
        if len(names) > 1 and any(not isinstance(v, list) or len(v) != len(names) for v in values):
            raise ConfigError(f"{name}.{key}: each value must be a list of {len(names)} values, one per name")
        axes.append([dict(zip(names, v)) if len(names) > 1 else {key: v} for v in values])
    return [{k: v for part in combination for k, v in part.items()} for combination in itertools.product(*axes)]


def _tune_section(config: dict[str, Any], domain: str) -> dict[str, Any]:
    section = config.get("tune")
    if not isinstance(section, dict) or not {"grid", "methods"} & set(section):
        raise ConfigError(f"the {domain} config has no tune section with a grid at this scale (docs/tuning.md)")
    unknown = set(section) - _KEYS
    if unknown:
        raise ConfigError(f"tune: unknown keys {sorted(unknown)}; allowed: {sorted(_KEYS)}")
    return section


def _check_settings(domain: str, overrides: list[dict[str, Any]]) -> None:
    """Refuse a grid setting the stock agent does not take (before any job runs)."""
    agent = get_domain(domain).shaping_agent
    unknown = sorted({key for candidate in overrides for key in candidate} - agent_arguments(agent))
    if unknown:
        raise ConfigError(f"tune.grid: {agent.__name__} takes no {unknown}")


def _own_case(domain: str, method: str, case: str | None) -> str:
    """The case whose settings of ``method`` are tuned: ``case``, or the one case ``method`` takes part in."""
    try:
        cases = [c for c in CASES if get_method(method).applies_to(domain, c)]
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    if case is None:
        if len(cases) != 1:
            raise ConfigError(f"{method} takes part in the cases {cases} on {domain}: give the case to tune (--case)")
        return cases[0]
    if case not in cases:
        raise ConfigError(f"{method} has no {case} agent on {domain}, so no meta-test settings of its own to tune "
                          "there")
    return case


def _own_grid(domain: str, section: dict[str, Any], method: str) -> tuple[dict[str, list[Any]], str]:
    """``tune.methods.<method>.grid``, else ``tune.grid``, with the grid's name."""
    entry = (section.get("methods") or {}).get(method)
    if entry is None:
        if "grid" not in section:
            raise ConfigError(f"the {domain} config has neither tune.methods.{method}.grid nor tune.grid at this "
                              "scale (docs/tuning.md)")
        return section["grid"], "tune.grid"
    if not isinstance(entry, dict) or set(entry) != {"grid"}:
        raise ConfigError(f"tune.methods.{method}: unknown keys {sorted(set(entry or {}) - {'grid'})}; "
                          "allowed: ['grid']")
    return entry["grid"], f"tune.methods.{method}.grid"


def plan_tuning(domain: str, config: dict[str, Any], seeds: list[int] | None = None, method: str | None = None,
                meta_out: str | Path | None = None, case: str | None = None, grid: dict[str, list[Any]] | None = None,
                ) -> tuple[list[Candidate], list[Job], dict[int, tuple[int, ...]]]:
    """The candidates, their jobs (``method``'s meta-training per seed first, then candidate by candidate) and each
    seed's tuning tasks.

    :param domain: domain name
    :param config: the resolved config (with a ``tune`` section)
    :param seeds: the seeds whose splits give the tasks (default: ``tune.seeds``, else 0-2)
    :param method: whose meta-test settings are tuned: ``None``, the shared ``test.agent`` (NO SHAPING on
        meta-training tasks), or a method's own settings of ``case`` (on held-out tasks)
    :param meta_out: the folder of ``method``'s meta-train jobs (``None``: the tuning's output folder); a sweep given
        the same ``meta_out`` reuses them
    :param case: the case of ``method``'s own settings (default: the one case it takes part in)
    :param grid: the grid instead of the config's (``--grid``); with ``method``, a key ``meta.<setting>`` tunes its
        own meta-training setting, and each such candidate meta-trains the method once per seed (under its
        ``candidates/<id>/``, unless its settings are the config's)
    :raises ConfigError: no or a bad ``tune`` section (or own settings), ``meta_out`` without a method that
        meta-trains, a method that does not take part in ``case``, ``meta.*`` settings of the shared agent or of a
        method that does not meta-train, or too few tasks to draw from
    """
    section = _tune_section(config, domain)
    try:
        check_method_agents(domain, config)
        check_method_meta(config)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    seeds = list(section.get("seeds", [0, 1, 2]) if seeds is None else seeds)
    per_seed = int(section.get("tasks_per_seed", 2))
    if method is None:
        if case is not None:
            raise ConfigError("the shared test.agent is tuned on NO SHAPING in the shaping case: a case needs a "
                              "method (--method)")
        if grid is None and "grid" not in section:
            raise ConfigError(f"the {domain} config has no tune.grid at this scale (docs/tuning.md)")
        method, overrides = METHOD, expand_grid(section["grid"] if grid is None else grid,
                                                "tune.grid" if grid is None else "--grid")
        if any(key.startswith(META_PREFIX) for candidate in overrides for key in candidate):
            raise ConfigError("meta.* settings belong to a method that meta-trains: give it (--method)")
        _check_settings(domain, overrides)
        horizon = {key: section[key] for key in _HORIZON if key in section}
        candidates = [Candidate(o, merge(config, {"test": {"agent": o, **horizon}})) for o in overrides]
    else:  # the sweep's horizon: the settings are chosen for the horizon they meta-test at
        case = _own_case(domain, method, case)
        grid, name = _own_grid(domain, section, method) if grid is None else (grid, "--grid")
        candidates = [_own_candidate(domain, o, config, method, case, name) for o in expand_grid(grid, name)]
    artifact = get_method(method).artifact_key
    if meta_out is not None and artifact is None:
        raise ConfigError(f"{method} does not meta-train, so there is no meta-training for --meta-out")
    spec = get_domain(domain)
    distribution, meta_domain = spec.make_distribution(config.get("distribution")), spec.meta_training_name
    n_train, n_test = config["split"]["n_train"], config["split"]["n_test"]
    splits = {s: distribution.split(n_train, n_test, seed=s) for s in sorted({*seeds, *SWEEP_SEEDS})}
    forbidden = {task.index for _, test in splits.values() for task in test}
    tasks = {}
    for seed in seeds:
        if case is None:  # the seed's meta-training tasks
            pool = list(splits[seed][0])
        else:  # held out from the seed's meta-training too: the tasks a longer test split of the seed would add
            pool = list(distribution.split(n_train, n_test + per_seed + len(forbidden), seed=seed)[1])[n_test:]
        allowed = [task.index for task in pool if task.index not in forbidden]
        if len(allowed) < per_seed:
            raise ConfigError(f"seed {seed}: {len(allowed)} tasks that no seed meta-tests on, "
                              f"tune.tasks_per_seed is {per_seed}")
        tasks[seed] = tuple(allowed[:per_seed])
    trainers: dict[str, Job] = {}  # by key: the config's meta-training of each seed, shared by the candidates whose
    testers = []                   # meta-training settings are the config's, and one per other candidate and seed
    for c in candidates:
        shared = artifact is not None and method_meta_settings(c.config, artifact) == method_meta_settings(config,
                                                                                                           artifact)
        for seed in seeds:
            trainer = None
            if artifact is not None:
                train = tuple(task.index for task in splits[seed][0])
                trainer = (Job(META_TRAIN, meta_domain, artifact, seed, config, train_indices=train,
                               home=None if meta_out is None else str(meta_out)) if shared else
                           Job(META_TRAIN, meta_domain, artifact, seed, c.config, train_indices=train, prefix=c.prefix))
                trainer = trainers.setdefault(trainer.key, trainer)
            testers += [Job(META_TEST, domain, method, seed, c.config, case=case or CASE, task_index=index,
                            dependency=trainer, prefix=c.prefix) for index in tasks[seed]]
    return candidates, [*trainers.values(), *testers], tasks


def _own_candidate(domain: str, overrides: dict[str, Any], config: dict[str, Any], method: str, case: str,
                   name: str) -> Candidate:
    """The candidate of ``method``'s own settings ``overrides`` (its ``meta.*`` keys over ``method_meta.<method>``)."""
    agent = {key: value for key, value in overrides.items() if not key.startswith(META_PREFIX)}
    meta = {key[len(META_PREFIX):]: value for key, value in overrides.items() if key.startswith(META_PREFIX)}
    override: dict[str, Any] = {"test": {OWN_AGENT_SECTIONS[case]: {method: agent}}}
    if meta:
        artifact = get_method(method).artifact_key
        if artifact is None:
            raise ConfigError(f"{name}: {method} does not meta-train, so it has no meta.* settings to tune")
        override["method_meta"] = {artifact: meta}
    candidate = Candidate(overrides, merge(config, override), method, case)
    try:
        check_method_agents(domain, candidate.config)
        check_method_meta(candidate.config)
    except ValueError as exc:
        raise ConfigError(f"{name}: {exc}") from exc
    return candidate


def reaches_fraction(steps: list[int], curve: list[float], fraction: float = PLATEAU_FRACTION) -> int | None:
    """The first gradient step at which ``curve`` has risen ``fraction`` of the way from its first value to its final
    value (``None``: a curve that ends no higher than it starts, i.e. learned nothing)."""
    if curve[-1] <= curve[0]:
        return None
    threshold = curve[0] + fraction * (curve[-1] - curve[0])
    return next(step for step, value in zip(steps, curve) if value >= threshold)


def _score(candidate: Candidate, results: dict[str, dict[str, Any]], jobs: list[Job],
           tasks: dict[int, tuple[int, ...]]) -> dict[str, Any]:
    """One candidate's record: per-task AUC and final return, their mean and median, counts and curves."""
    mine = [results[job.id] for job in jobs if job.prefix == candidate.prefix and job.kind == META_TEST]
    curves = stats.collect_curves(mine, tasks)
    aucs, finals = stats.auc(curves), curves.returns[..., -1]
    steps = curves.gradient_steps.tolist()
    median = np.median(curves.pooled, axis=0)
    per_task = [{"seed": seed, "task_index": int(index), "auc": round(float(aucs[i, j]), 6),
                 "final_return": round(float(finals[i, j]), 6)}
                for i, seed in enumerate(curves.seeds) for j, index in enumerate(curves.task_indices[i])]
    return {
        "id": candidate.id, "overrides": candidate.overrides, "agent": candidate.settings,
        "meta": candidate.meta_settings,
        "per_task": per_task,
        "auc": {"mean": round(float(aucs.mean()), 6), "median": round(float(np.median(aucs)), 6)},
        "final_return": {"mean": round(float(finals.mean()), 6), "median": round(float(np.median(finals)), 6)},
        "env_steps": sum(r["env_steps"] for r in mine), "updates": sum(r["updates"] for r in mine),
        "wall_time_s": round(sum(r["wall_time_s"] for r in mine), 1),
        "curve": {"gradient_steps": steps, "mean": np.round(curves.pooled.mean(axis=0), 6).tolist(),
                  "median": np.round(median, 6).tolist()},
        "reaches_80pct_at": reaches_fraction(steps, median.tolist()),
    }


def rank(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``records`` best first, by mean AUC, then mean final return (the grid's order on a full tie); each gets its
    ``rank`` (1 = chosen)."""
    ordered = sorted(records, key=lambda r: (-r["auc"]["mean"], -r["final_return"]["mean"]))
    return [{**record, "rank": i + 1} for i, record in enumerate(ordered)]


def tune(domain: str, scale: str = "smoke", out: str | Path = "tune", seeds: list[int] | None = None,
         workers: int | None = None, backend: str = "local", ray_address: str | None = None, torch_threads: int = 1,
         verbose: int = 0, progress: bool = True, config_file: str | Path | None = None, method: str | None = None,
         meta_out: str | Path | None = None, case: str | None = None,
         grid: dict[str, list[Any]] | None = None) -> dict[str, Any]:
    """Run (or resume) the tuning of ``domain``'s shared meta-test agent (or of ``method``'s own settings) at
    ``scale`` and write its table.

    :param domain: domain name (its config's ``tune`` section at ``scale`` gives the grid)
    :param scale: ``smoke``, ``small`` or ``paper``
    :param out: output folder; finished jobs found there are not run again
    :param seeds: the seeds whose splits give the tasks (default: ``tune.seeds``)
    :param workers: parallel jobs (default: the machine's CPUs; 1 runs the jobs in this process)
    :param backend: ``local`` or ``ray``
    :param ray_address: Ray cluster address (implies ``backend="ray"``)
    :param torch_threads: torch threads per job
    :param verbose: 1: a line per finished job; 2: also SB3's logs
    :param progress: show the progress bar over jobs
    :param config_file: a config file instead of the packaged one
    :param method: ``None`` (the shared ``test.agent``, on NO SHAPING) or a method whose own settings of ``case`` are
        tuned (``test.shaping_agents.<method>`` or ``test.method_agents.<method>``)
    :param meta_out: the folder of ``method``'s meta-train jobs (default: ``out``), e.g. the sweep's ``--meta-out``
    :param case: the case of ``method``'s own settings (default: the one case it takes part in)
    :param grid: the grid instead of the config's (``--grid``; :func:`plan_tuning`)
    :return: the record written to ``tuning.json`` (candidates best first)
    """
    set_torch_threads(torch_threads)
    config = load_config(domain, scale, config_file)
    candidates, jobs, tasks = plan_tuning(domain, config, seeds, method, meta_out, case, grid)
    chosen = candidates[0]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with make_backend(backend, workers, torch_threads, verbose, ray_address) as runner:
        results = run_jobs(jobs, out, runner, progress, verbose, f"tune {domain}")
    seeds = sorted(tasks)
    own = chosen.case is not None
    command = (f"sb3-metashape tune --domain {domain} --scale {scale} --out {out} --seeds {seeds_text(seeds)}"
               + (f" --method {chosen.method} --case {chosen.case}" if own else "")
               + (f" --meta-out {meta_out}" if meta_out else "") + (f" --workers {workers}" if workers else "")
               + (f" --config {config_file}" if config_file else "")
               + "".join(f" --grid {key}={','.join(map(show_value, values))}" for key, values in (grid or {}).items()))
    horizon = chosen.config["test"]
    stock = get_domain(domain).shaping_agent.__name__
    if chosen.case == "adaptation":
        agent = f"the adaptation agent of {chosen.method}"
    elif own:
        agent = f"{stock} on the raw task" if chosen.method == METHOD else f"{stock} shaped by {chosen.method}"
    else:
        agent = stock
    section = config["tune"]
    if grid is None:
        grid = section["grid"] if not own or chosen.method not in (section.get("methods") or {}) \
            else section["methods"][chosen.method]["grid"]
    record = {
        "domain": domain, "scale": scale, "case": chosen.case or CASE, "method": chosen.method,
        "agent": agent, "settings_key": chosen.settings_key, "command": command, "package_version": __version__,
        **({"meta_key": chosen.meta_key} if any(c.meta_settings for c in candidates) else {}),
        "seeds": seeds, "tasks": {seed: list(t) for seed, t in tasks.items()},
        "horizon": {key: horizon[key] for key in _HORIZON}, "grid": grid,
        "base_agent": config["test"].get(OWN_AGENT_SECTIONS[chosen.case], {}).get(chosen.method, {}) if own
        else config["test"]["agent"],
        "selection": "mean AUC over tasks, then mean final return",
        "wall_time_s": round(sum(r["wall_time_s"] for r in results.values()), 1),
        "candidates": rank([_score(c, results, jobs, tasks) for c in candidates]),
    }
    atomic_write_text(out / TUNING_FILE, json.dumps(record, indent=1) + "\n")
    atomic_write_text(out / TABLE_FILE, render_tuning(record))
    tuning_curves(record, out / FIGURE_FILE)
    return record
