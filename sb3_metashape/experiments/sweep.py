"""One reproduction sweep (a domain, a case, a scale, seeds and methods): plan, run, check, summarise, draw, report.

:func:`reproduce` is what ``sb3-metashape reproduce`` runs. Its outputs under ``out``: the per-job result files
(:mod:`~sb3_metashape.experiments.runner`), ``run.json`` (what the folder holds: domain, case, scale, methods, the
seeds run so far and their splits), ``summary.json``, ``REPORT.md`` and ``figures/*.png``. ``summary.json`` also holds
the reference gates of the sweep's case (``gates``, :func:`~sb3_metashape.experiments.gates.evaluate_gates`),
``can_rank`` (whether they all passed) and the case's ``comparisons``
(:func:`~sb3_metashape.experiments.gates.evaluate_comparisons`); on mazes and CartPoles, the prior quality of every
meta-learned prior on its seed's test tasks (``prior_quality``,
:func:`~sb3_metashape.experiments.prior_quality.sweep_prior_quality`).

**Shards.** ``seeds`` is the shard: a call runs the jobs of those seeds that have no record, then builds the summary
from every recorded job of the folder, the seeds of earlier calls included (``coverage``: the seeds in, those still
incomplete, and whether every seed of :data:`PROTOCOL_SEEDS` is in). The records are small files that can be
committed; the artifacts can be left behind (docs/experiments.md#a-sweep-longer-than-a-session).
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sb3_metashape.experiments import figures, gates, prior_quality, stats
from sb3_metashape.experiments.config import AGENT_SETTINGS, ConfigError, load_config
from sb3_metashape.experiments.domains import CASES, get_domain
from sb3_metashape.experiments.methods import METHODS, OWN_AGENT_SECTIONS, method_agent_kwargs
from sb3_metashape.experiments.report import render_report
from sb3_metashape.experiments.results import check_counts
from sb3_metashape.experiments.backends import make_backend
from sb3_metashape.experiments.runner import META_TEST, META_TRAIN, PRIOR_QUALITY, Job, Split, plan
from sb3_metashape.experiments.scheduler import load_records, run_jobs
from sb3_metashape.common.files import atomic_write_text
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.version import __version__

__all__ = ["PROTOCOL_SEEDS", "SweepFolderError", "check_comparisons", "check_gates", "default_methods", "reproduce",
           "summarize_sweep"]

#: the seeds of the paper's protocol: a sweep is complete when all of them are in
PROTOCOL_SEEDS = tuple(range(5))


class SweepFolderError(ValueError):
    """The output folder holds a sweep of another domain or case."""


def default_methods(domain: str, case: str) -> list[str]:
    """Every registered method that takes part in ``case`` on ``domain``, in registry order."""
    return [name for name, method in METHODS.items() if method.applies_to(domain, case)]


def _previous_run(out: Path, domain: str, case: str, scale: str, agent_settings: str) -> dict[str, Any] | None:
    """The folder's ``run.json`` (``None``: a new folder), refusing one of another domain, case, scale or agent
    settings (its summary would be replaced)."""
    path = out / "run.json"
    if not path.exists():
        return None
    try:
        previous = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SweepFolderError(f"{path}: unreadable ({exc}); delete it if the folder is yours") from exc
    theirs = (previous.get("domain"), previous.get("case"), previous.get("scale"),
              previous.get("agent_settings", AGENT_SETTINGS[0]))
    if theirs != (domain, case, scale, agent_settings):
        raise SweepFolderError(f"{out} holds the sweep {theirs[0]}/{theirs[1]} at scale {theirs[2]} with "
                               f"{theirs[3]} agent settings; use another --out for {domain}/{case} at scale {scale} "
                               f"with {agent_settings} agent settings")
    return previous


def _checked_specs(section: str, case_specs: Callable[[dict[str, Any], str], list[dict[str, Any]]],
                   config: dict[str, Any], domain: str, case: str) -> list[dict[str, Any]]:
    """``case``'s validated specs of ``section``, once no case has specs for a case the domain lacks or a spec that
    names a method which is not registered or does not take part in ``domain`` and its case: they could never be
    evaluated."""
    specs = {c: case_specs(config, c) for c in CASES}
    for spec_case, listed in specs.items():
        if listed and spec_case not in get_domain(domain).cases:
            raise ConfigError(f"{section}.{spec_case}: {domain} has no {spec_case} case (its cases: "
                              f"{list(get_domain(domain).cases)})")
        for spec in listed:
            for name in gates.spec_methods(spec):
                if name not in METHODS or not METHODS[name].applies_to(domain, spec_case):
                    raise ConfigError(f"{section}.{spec_case}: {spec['name']!r} names {name!r}, which does not take "
                                      f"part in {domain}/{spec_case}; methods: {default_methods(domain, spec_case)}")
    return specs[case]


def check_gates(config: dict[str, Any], domain: str, case: str) -> list[dict[str, Any]]:
    """The validated gates of ``case``, once the gates of every case name registered methods that take part in
    ``domain`` and that case.

    :raises ConfigError: a bad gate (:func:`~sb3_metashape.experiments.gates.case_gates`) or one naming a method
        that is not registered or does not take part in this domain and its case (it could never be evaluated)
    """
    return _checked_specs("gates", gates.case_gates, config, domain, case)


def check_comparisons(config: dict[str, Any], domain: str, case: str) -> list[dict[str, Any]]:
    """The validated comparisons of ``case``, checked as :func:`check_gates` checks the gates.

    :raises ConfigError: a bad comparison (:func:`~sb3_metashape.experiments.gates.case_comparisons`) or one naming a
        method that is not registered or does not take part in this domain and its case
    """
    return _checked_specs("comparisons", gates.case_comparisons, config, domain, case)


def summarize_sweep(jobs: list[Job], results: dict[str, dict[str, Any]], splits: list[Split],
                    config: dict[str, Any]) -> dict[str, Any]:
    """Check the counts, compute the statistics of every meta-tested method, and evaluate the case's gates and
    comparisons.

    :param jobs: the sweep's jobs
    :param results: their results, by job id
    :param splits: the split of each seed
    :param config: the sweep's config
    :raises CountsMismatchError: methods that used different env interactions or updates
    """
    meta = [results[job.id] for job in jobs if job.kind == META_TRAIN]
    tests = [results[job.id] for job in jobs if job.kind == META_TEST]
    check_counts(meta, "meta-training", ("seed",))
    check_counts(tests, "meta-testing", ("seed", "task_index"))
    by_method, meta_by_method = _by_method(tests), _by_method(meta)
    test_tasks = {split.seed: split.test for split in splits}
    curves, counts = {}, {}
    for name, method_results in by_method.items():
        curves[name] = stats.collect_curves(method_results, test_tasks)
        trained = sorted(meta_by_method.get(METHODS[name].artifact_key or "", []), key=lambda r: r["seed"])
        per_seed = {key: dict.fromkeys(sorted(test_tasks), 0) for key in ("env_steps", "updates")}
        for result in method_results:
            for key, sums in per_seed.items():
                sums[result["seed"]] += result[key]
        counts[name] = {
            "meta_train": {"env_steps": [r["env_steps"] for r in trained],
                           "updates": [r["updates"] for r in trained]} if trained else None,
            "meta_test": {key: list(sums.values()) for key, sums in per_seed.items()},
        }
    summary = stats.summarize(curves, counts, config)
    for name, method_results in by_method.items():
        summary["methods"][name]["one_action_falls"] = stats.one_action_falls(method_results)
    case = next(job.case for job in jobs if job.kind == META_TEST)
    summary["gates"] = gates.evaluate_gates(curves, gates.case_gates(config, case), config)
    summary["can_rank"] = gates.can_rank(summary["gates"])
    summary["comparisons"] = gates.evaluate_comparisons(curves, gates.case_comparisons(config, case), config)
    summary["wall_time_s"] = {kind: round(sum(r["wall_time_s"] for r in group), 1)
                              for kind, group in (("meta_train", meta), ("meta_test", tests))}
    summary["rebuilds"] = [{"method": r["method"], "seed": r["seed"], "machine": r.get("machine"),
                            "rebuilds": r["rebuilds"]}
                           for r in meta if r.get("rebuilds")]
    return summary


def _by_method(results: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Results grouped by their method, in their order."""
    grouped: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for result in results:
        grouped[result["method"]].append(result)
    return grouped


def reproduce(domain: str, case: str = "shaping", scale: str = "smoke", seeds: list[int] | None = None,
              methods: list[str] | None = None, out: str | Path = "results", workers: int | None = None,
              backend: str = "local", ray_address: str | None = None, torch_threads: int = 1, verbose: int = 0,
              progress: bool = True, config_file: str | Path | None = None,
              meta_out: str | Path | None = None, agent_settings: str = "per-method") -> dict[str, Any]:
    """Run (or resume) a sweep and write its summary, report and figures.

    :param domain: one of :data:`~sb3_metashape.experiments.domains.DOMAIN_NAMES`
    :param case: ``shaping`` or ``adaptation``
    :param scale: ``smoke``, ``small`` or ``paper`` (a block of the domain's config file)
    :param seeds: the runs to run now, the shard (default 0-4, as the paper); the summary covers every seed recorded
        in ``out``
    :param methods: the methods (default: the folder's, else all that take part in the domain and case); every shard
        of a folder has the folder's methods, and may add methods to them: the summary then covers the seeds whose
        jobs of every method are recorded
    :param out: output folder (one per domain and case); finished jobs found there are not run again
    :param workers: parallel jobs (default: the machine's CPUs; 1 runs the jobs in this process)
    :param backend: ``local`` or ``ray``
    :param ray_address: Ray cluster address (``auto`` or ``HOST:PORT``; implies ``backend="ray"``)
    :param torch_threads: torch threads per job
    :param verbose: 1: a line per finished job; 2: also SB3's logs inside each job
    :param progress: show the progress bar over jobs
    :param config_file: a config file instead of the packaged one of ``domain``
    :param meta_out: the folder of the meta-training jobs (default: ``out``); the sweeps of both cases of a domain
        share one meta-training per method and seed when they are given the same one (run them one after the other)
    :param agent_settings: ``per-method`` (each method's own settings of the case over ``test.agent``, chosen by
        ``sb3-metashape tune --method``) or ``shared`` (``test.agent`` for every method, the own settings ignored)
    :return: the summary (as written to ``summary.json``)
    :raises SweepFolderError: ``out`` holds a sweep of another domain, case or scale, or of methods that ``methods``
        leaves out
    """
    set_torch_threads(torch_threads)
    spec = get_domain(domain)
    if agent_settings not in AGENT_SETTINGS:
        raise ValueError(f"agent_settings must be one of {AGENT_SETTINGS}, got {agent_settings!r}")
    config = load_config(domain, scale, config_file)
    if agent_settings == "shared":
        config = {**config, "test": {key: value for key, value in config["test"].items()
                                     if key not in OWN_AGENT_SECTIONS.values()}}
    out = Path(out)
    previous = _previous_run(out, domain, case, scale, agent_settings)
    shard = list(PROTOCOL_SEEDS) if seeds is None else list(seeds)
    if methods is None:
        methods = previous["methods"] if previous else default_methods(domain, case)
    elif previous and (dropped := [name for name in previous["methods"] if name not in methods]):
        raise SweepFolderError(f"{out} holds a sweep of the methods {previous['methods']}, and --methods leaves out "
                               f"{dropped}; run every shard with the folder's methods (more may be added), or use "
                               f"another --out")
    methods = list(methods)
    all_seeds = sorted({*shard, *(previous["seeds"] if previous else [])})
    jobs, splits = plan(domain, case, config, all_seeds, methods, meta_out)
    check_gates(config, domain, case)  # before any job runs
    check_comparisons(config, domain, case)
    out.mkdir(parents=True, exist_ok=True)
    agents = {"shared": config["test"]["agent"], "own": {name: own for name in methods
                                                          if (own := method_agent_kwargs(config, name, case))}}
    run = {"domain": domain, "case": case, "scale": scale, "seeds": all_seeds, "methods": methods,
           "meta_out": None if meta_out is None else str(meta_out), "agent_settings": agent_settings,
           "agents": agents, "package_version": __version__}
    atomic_write_text(out / "run.json", json.dumps({**run, "config": config, "splits": {
        s.seed: {"train": list(s.train), "test": list(s.test)} for s in splits}}, indent=1) + "\n")
    with make_backend(backend, workers, torch_threads, verbose, ray_address) as runner:
        run_jobs([job for job in jobs if job.seed in shard], out, runner, progress, verbose, f"{domain}/{case}")
    records = load_records(jobs, out)
    coverage = _coverage(jobs, records, all_seeds)
    jobs = [job for job in jobs if job.seed in coverage["seeds"]]
    summary = summarize_sweep(jobs, records, [s for s in splits if s.seed in coverage["seeds"]], config)
    summary["run"] = {**run, "seeds": coverage["seeds"]}
    summary["coverage"] = coverage
    paths = figures.domain_figures(summary, domain, case, out / "figures")
    qualities = {(job.method, job.seed): records[job.id] for job in jobs if job.kind == PRIOR_QUALITY}
    if qualities:
        summary["prior_quality"] = prior_quality.sweep_prior_quality(list(qualities.values()), domain)
        ours = summary["prior_quality"]["methods"].get(stats.REFERENCE)
        record = stats.value_map_statistics(ours) if spec.has_optimal_values and ours else None
        if record is not None:  # Figure 2: V_theta beside V* on a test maze, as its prior-quality job recorded it
            summary["figure2"] = record
            drawn = qualities[stats.REFERENCE, record["prior_seed"]]["value_map"]
            task = spec.make_distribution(config.get("distribution")).task(drawn["task_index"])
            paths.append(figures.value_map(drawn["values"], task, record, out / "figures" / figures.FIGURE2_FILE))
    summary["figures"] = [str(path.relative_to(out)) for path in paths]
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    atomic_write_text(out / "REPORT.md", render_report(summary))
    return summary


def _coverage(jobs: list[Job], records: dict[str, dict[str, Any]], seeds: list[int]) -> dict[str, Any]:
    """Which seeds have every job recorded (``seeds``), how far the others are (``incomplete``: seed -> recorded and
    planned jobs), and whether every seed of :data:`PROTOCOL_SEEDS` is in (``complete``)."""
    planned = {seed: [job for job in jobs if job.seed == seed] for seed in seeds}
    done = {seed: sum(job.id in records for job in seed_jobs) for seed, seed_jobs in planned.items()}
    seeds_in = [seed for seed in seeds if done[seed] == len(planned[seed])]
    return {"seeds": seeds_in, "protocol_seeds": list(PROTOCOL_SEEDS),
            "complete": set(PROTOCOL_SEEDS) <= set(seeds_in),
            "incomplete": {seed: {"recorded": done[seed], "jobs": len(planned[seed])}
                           for seed in seeds if seed not in seeds_in}}
