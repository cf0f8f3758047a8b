"""One reproduction sweep (a domain, a case, a scale, seeds and methods): plan, run, check, summarise, draw, report.

:func:`reproduce` is what ``sb3-metashape reproduce`` runs. Its outputs under ``out``: the per-job result files
(:mod:`~sb3_metashape.experiments.runner`), ``run.json`` (what the folder holds: domain, case, scale, seeds, splits),
``summary.json``, ``REPORT.md`` and ``figures/*.png``. ``summary.json`` also holds the reference gates of the sweep's
case (``gates``, :func:`~sb3_metashape.experiments.stats.evaluate_gates`) and ``can_rank``: whether they all passed;
on mazes and CartPoles, the prior quality of every meta-learned prior on its seed's test tasks (``prior_quality``,
:func:`~sb3_metashape.experiments.prior_quality.sweep_prior_quality`).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

from sb3_metashape.experiments import figures, prior_quality, stats
from sb3_metashape.experiments.config import ConfigError, load_config
from sb3_metashape.experiments.domains import get_domain
from sb3_metashape.experiments.methods import METHODS
from sb3_metashape.experiments.report import render_report
from sb3_metashape.experiments.results import check_counts
from sb3_metashape.experiments.backends import make_backend
from sb3_metashape.experiments.runner import META_TRAIN, Job, Split, plan, run_jobs
from sb3_metashape.common.files import atomic_write_text
from sb3_metashape.shaping.wrappers import Potential
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.version import __version__

__all__ = ["SweepFolderError", "check_gates", "default_methods", "reproduce", "summarize_sweep"]


class SweepFolderError(ValueError):
    """The output folder holds a sweep of another domain or case."""


def default_methods(domain: str, case: str) -> list[str]:
    """Every registered method that takes part in ``case`` on ``domain``, in registry order."""
    return [name for name, method in METHODS.items() if method.applies_to(domain, case)]


def _claim(out: Path, record: dict[str, Any]) -> None:
    """Write ``run.json``, refusing a folder that holds another domain or case (its summary would be replaced)."""
    path = out / "run.json"
    if path.exists():
        try:
            previous = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise SweepFolderError(f"{path}: unreadable ({exc}); delete it if the folder is yours") from exc
        theirs = (previous.get("domain"), previous.get("case"))
        if theirs != (record["domain"], record["case"]):
            raise SweepFolderError(f"{out} holds the sweep {theirs[0]}/{theirs[1]}; use another --out for "
                                   f"{record['domain']}/{record['case']}")
    atomic_write_text(path, json.dumps(record, indent=1) + "\n")


def check_gates(config: dict[str, Any], domain: str, case: str) -> list[dict[str, Any]]:
    """The validated gates of ``case``: each names registered methods that take part in ``domain`` and ``case``.

    :raises ConfigError: a bad gate (:func:`~sb3_metashape.experiments.stats.case_gates`) or one naming a method
        that is not registered or does not take part in this domain and case (it could never be evaluated)
    """
    gates = stats.case_gates(config, case)
    for gate in gates:
        for name in (gate["better"], gate["than"]) if gate["kind"] == "comparison" else (gate["method"],):
            if name not in METHODS or not METHODS[name].applies_to(domain, case):
                raise ConfigError(f"gates.{case}: gate {gate['name']!r} names {name!r}, which does not take part in "
                                  f"{domain}/{case}; methods: {default_methods(domain, case)}")
    return gates


def summarize_sweep(jobs: list[Job], results: dict[str, dict[str, Any]], splits: list[Split],
                    config: dict[str, Any]) -> dict[str, Any]:
    """Check the counts, compute the statistics of every meta-tested method and evaluate the case's gates.

    :param jobs: the sweep's jobs
    :param results: their results, by job id
    :param splits: the split of each seed
    :param config: the sweep's config
    :raises CountsMismatchError: methods that used different env interactions or updates
    """
    meta = [results[job.id] for job in jobs if job.kind == META_TRAIN]
    tests = [results[job.id] for job in jobs if job.kind != META_TRAIN]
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
    case = next(job.case for job in jobs if job.kind != META_TRAIN)
    summary["gates"] = stats.evaluate_gates(curves, stats.case_gates(config, case), config)
    summary["can_rank"] = stats.can_rank(summary["gates"])
    summary["wall_time_s"] = {kind: round(sum(r["wall_time_s"] for r in group), 1)
                              for kind, group in (("meta_train", meta), ("meta_test", tests))}
    return summary


def _by_method(results: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Results grouped by their method, in their order."""
    grouped: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for result in results:
        grouped[result["method"]].append(result)
    return grouped


def _meta_learned_priors(out: Path, jobs: list[Job]) -> dict[str, dict[int, Potential]]:
    """The meta-learned potential of each seed of every meta-trained method (its shaping-only potential: ``V_theta``
    from ``prior.pt``, Rainbow's from its model)."""
    priors: dict[str, dict[int, Potential]] = defaultdict(dict)
    for job in jobs:
        potential_fn = METHODS[job.method].potential
        if job.kind == META_TRAIN and potential_fn is not None:
            priors[job.method][job.seed] = potential_fn(job.context(), job.folder(out), None)[0]
    return dict(priors)


def reproduce(domain: str, case: str = "shaping", scale: str = "smoke", seeds: list[int] | None = None,
              methods: list[str] | None = None, out: str | Path = "results", workers: int | None = None,
              backend: str = "local", ray_address: str | None = None, torch_threads: int = 1, verbose: int = 0,
              progress: bool = True, config_file: str | Path | None = None,
              meta_out: str | Path | None = None) -> dict[str, Any]:
    """Run (or resume) a sweep and write its summary, report and figures.

    :param domain: one of :data:`~sb3_metashape.experiments.domains.DOMAIN_NAMES`
    :param case: ``shaping`` or ``adaptation``
    :param scale: ``smoke``, ``small`` or ``paper`` (a block of the domain's config file)
    :param seeds: the runs (default 0-4, as the paper)
    :param methods: the methods (default: all that take part in the domain and case)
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
    :return: the summary (as written to ``summary.json``)
    """
    set_torch_threads(torch_threads)
    spec = get_domain(domain)
    config = load_config(domain, scale, config_file)
    seeds = list(range(5)) if seeds is None else list(seeds)
    methods = default_methods(domain, case) if methods is None else list(methods)
    jobs, splits = plan(domain, case, config, seeds, methods, meta_out)
    check_gates(config, domain, case)  # before any job runs
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = {"domain": domain, "case": case, "scale": scale, "seeds": seeds, "methods": methods,
           "meta_out": None if meta_out is None else str(meta_out), "package_version": __version__}
    _claim(out, {**run, "config": config,
                 "splits": {s.seed: {"train": list(s.train), "test": list(s.test)} for s in splits}})
    with make_backend(backend, workers, torch_threads, verbose, ray_address) as runner:
        results = run_jobs(jobs, out, runner, progress, verbose, f"{domain}/{case}")
    summary = summarize_sweep(jobs, results, splits, config)
    summary["run"] = run
    paths = figures.domain_figures(summary, domain, case, out / "figures")
    priors = _meta_learned_priors(out, jobs) if domain in prior_quality.REFERENCES else {}
    if priors:
        distribution = spec.make_distribution(config.get("distribution"))
        test_tasks = {split.seed: [distribution.task(k) for k in split.test] for split in splits}
        summary["prior_quality"] = prior_quality.sweep_prior_quality(priors, test_tasks, domain)
        ours = summary["prior_quality"]["methods"].get(stats.REFERENCE)
        record = stats.value_map_statistics(ours) if spec.has_optimal_values and ours else None
        if record is not None:  # Figure 2: V_theta beside V* on the test mazes
            summary["figure2"] = record
            seed = record["prior_seed"]
            paths.append(figures.value_map(priors[stats.REFERENCE][seed], test_tasks[seed][0], record,
                                           out / "figures" / figures.FIGURE2_FILE))
    summary["figures"] = [str(path.relative_to(out)) for path in paths]
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    atomic_write_text(out / "REPORT.md", render_report(summary))
    return summary
