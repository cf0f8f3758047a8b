"""The command line: ``sb3-metashape reproduce --domain mazes --case shaping --scale small --out results/mazes``,
``sb3-metashape tune --domain mazes --scale small --out tune/mazes`` (the meta-test agent's settings) and
``sb3-metashape prior-quality runs/mazes/seed0/meta/ours/prior.pt --domain mazes`` (what a prior has learned)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
import traceback
from typing import Any

import yaml

from sb3_metashape.experiments.config import AGENT_SETTINGS, SCALES
from sb3_metashape.experiments.domains import CASES, DOMAIN_NAMES

__all__ = ["PRIOR_QUALITY_DOMAINS", "build_parser", "main", "parse_seeds"]

#: the domains ``prior-quality`` takes: those of ``prior_quality.REFERENCES`` (not imported here: it loads torch)
PRIOR_QUALITY_DOMAINS = ("mazes", "cartpoles")


def parse_grid_axis(text: str) -> tuple[str, list[Any]]:
    """``"learning_rate=0.001,0.0003"`` -> ``("learning_rate", [0.001, 0.0003])``: each value read as YAML.

    :param text: ``SETTING=V1,V2,...``
    :raises argparse.ArgumentTypeError: not of that form
    """
    key, equals, values = text.partition("=")
    if not equals or not key.strip() or not values.strip():
        raise argparse.ArgumentTypeError(f"a grid axis looks like setting=v1,v2, got {text!r}")
    return key.strip(), [yaml.safe_load(value) for value in values.split(",")]


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> ``[0, 1, 2, 3, 4]``; ``"0,2,5-6"`` -> ``[0, 2, 5, 6]``.

    :param text: comma-separated seeds and inclusive ranges
    :raises argparse.ArgumentTypeError: not of that form
    """
    seeds: list[int] = []
    try:
        for part in text.split(","):
            low, _, high = part.strip().partition("-")
            seeds += range(int(low), int(high or low) + 1)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"seeds must look like 0-4 or 0,2,3, got {text!r}") from exc
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"seeds must be distinct non-negative integers, got {text!r}")
    return seeds


def _methods(values: list[str]) -> list[str]:
    return [name for value in values for name in value.split(",") if name]


def _job_options(parser: argparse.ArgumentParser) -> None:
    """The options of how jobs run, shared by ``reproduce`` and ``tune``."""
    parser.add_argument("--workers", type=int, help="parallel jobs (default: the CPUs; 1 runs them in this process)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--ray-address", help="run every job as a Ray task on this cluster (auto or HOST:PORT)")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch threads per job (default: 1)")
    parser.add_argument("--config", dest="config_file", help="a config file instead of the packaged one")
    parser.add_argument("--verbose", "-v", action="count", default=0,
                        help="-v: a line per finished job; -vv: also SB3's logs inside each job")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    """The ``sb3-metashape`` argument parser."""
    parser = argparse.ArgumentParser(prog="sb3-metashape", description="Reproduce the experiments of the paper.")
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser(
        "reproduce", help="run (or resume) one sweep: a domain, a case, a scale, seeds and methods",
        description="Meta-train every method on each seed, meta-test it on the seed's test tasks, check that all "
        "methods used the same env interactions and updates, and write summary.json, REPORT.md and figures/. "
        "Finished jobs in --out are not run again. --seeds is the shard: the report covers every seed recorded in "
        "--out, and a shard run on a clone that holds only the records runs only the jobs they lack.")
    run.add_argument("--domain", required=True, choices=DOMAIN_NAMES)
    run.add_argument("--case", default="shaping", choices=CASES, help="meta-test case (default: shaping)")
    run.add_argument("--scale", default="smoke", choices=SCALES, help="a block of the domain's config file")
    run.add_argument("--seeds", type=parse_seeds, default=list(range(5)),
                     help="the seeds to run now, e.g. 0-4 (default) or 0,2")
    run.add_argument("--methods", nargs="+", metavar="METHOD",
                     help="methods, space- or comma-separated (default: the folder's, else all that take part in the "
                     "domain and case)")
    run.add_argument("--out", required=True, help="output folder, one per domain and case")
    run.add_argument("--meta-out", help="folder of the meta-training jobs (default: --out); the sweeps of both cases "
                     "of a domain meta-train once when given the same one")
    run.add_argument("--agent-settings", choices=AGENT_SETTINGS, default=AGENT_SETTINGS[0],
                     help="per-method (default): each method's own meta-test settings of the case over test.agent; "
                     "shared: test.agent for every method")
    _job_options(run)
    tune = commands.add_parser(
        "tune", help="choose the shared meta-test agent's settings (or a method's own) by a grid search on tasks no "
        "sweep tests on",
        description="Meta-test NO SHAPING with every candidate of the config's tune.grid on the first meta-training "
        "tasks of each seed's split (with --method, that method in --case, meta-trained once per seed, with every "
        "candidate of tune.methods.<method>.grid, else of tune.grid, on tasks held out from meta-training and "
        "meta-testing), rank the candidates by mean AUC (then final return), and write tuning.json, TUNING.md and "
        "tuning_curves.png (docs/tuning.md). Finished jobs in --out are not run again.")
    tune.add_argument("--domain", required=True, choices=DOMAIN_NAMES)
    tune.add_argument("--scale", default="smoke", choices=SCALES, help="a block of the domain's config file")
    tune.add_argument("--seeds", type=parse_seeds, help="seeds whose splits give the tasks, e.g. 0-2 "
                      "(default: the config's tune.seeds)")
    tune.add_argument("--out", required=True, help="output folder, one per domain, scale and method")
    tune.add_argument("--method", help="a method whose own settings are tuned (test.shaping_agents.<method> or "
                      "test.method_agents.<method>); default: the shared test.agent, on NO SHAPING")
    tune.add_argument("--case", choices=CASES, help="the case of --method's settings (default: the one case it "
                      "takes part in)")
    tune.add_argument("--meta-out", help="folder of --method's meta-training jobs (default: --out); give the sweep's "
                      "--meta-out and the sweep reuses them")
    tune.add_argument("--grid", action="append", type=parse_grid_axis, metavar="SETTING=V1,V2,...",
                      help="a grid axis instead of the config's grid (repeat for more axes); with --method, "
                      "meta.<setting> tunes its own meta-training setting (method_meta.<method>), e.g. "
                      "--grid meta.inner_learning_rate=0.01,0.001")
    _job_options(tune)
    quality = commands.add_parser(
        "prior-quality", help="how close prior files come to the reference values (V* on mazes) on a seed's test "
        "tasks: rank, scale and near termination",
        description="Evaluate each prior file on the seed's meta-test tasks (the split a sweep at --scale draws) "
        "against the domain's reference values (mazes: V* in closed form; cartpoles: Monte-Carlo returns of a "
        "reference controller) and print one row per prior: the median over tasks of Spearman, Pearson, MAE and, "
        "one step before termination, the mean prior value, the mean reference and their MAE "
        "(docs/prior_quality.md).")
    quality.add_argument("priors", nargs="+", metavar="PRIOR", help="prior files (prior.pt)")
    quality.add_argument("--domain", required=True, choices=PRIOR_QUALITY_DOMAINS)
    quality.add_argument("--scale", default="small", choices=SCALES, help="the config block whose distribution and "
                         "split give the tasks (default: small)")
    quality.add_argument("--seed", type=int, default=0, help="the seed whose split gives the test tasks (default: 0)")
    quality.add_argument("--n-tasks", type=int, default=40, metavar="N", help="the first N test tasks; above the "
                         "config's n_test, the split is drawn with n_test = N, whose first tasks are the sweep's "
                         "(default: 40)")
    quality.add_argument("--config", dest="config_file", help="a config file instead of the packaged one")
    quality.add_argument("--out", metavar="FILE.json", help="also write the per-task rows and summaries there")
    return parser


def _prior_quality(args: argparse.Namespace) -> str:
    """Run ``prior-quality``: print the table (and write the JSON); return the closing line."""
    from sb3_metashape.common.files import atomic_write_text
    from sb3_metashape.experiments.prior_quality import format_table, prior_file_quality

    record = prior_file_quality(args.priors, args.domain, args.scale, args.seed, args.n_tasks, args.config_file)
    print(format_table([entry["path"] for entry in record["priors"]], [entry["summary"] for entry in record["priors"]]))
    if args.out:
        atomic_write_text(args.out, json.dumps(record, indent=1) + "\n")
    n_priors = len(record["priors"])
    return (f"{args.domain} ({args.scale}, seed {args.seed}): {n_priors} prior{'s' * (n_priors > 1)} on "
            f"{len(record['task_indices'])} test tasks against {record['reference']}"
            f"{f'; wrote {args.out}' if args.out else ''}")


def _interrupt(signum: int, frame: Any) -> None:
    """SIGTERM stops a run as Ctrl-C does: the pool's workers are stopped with it, finished jobs stay recorded."""
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``sb3-metashape`` console script.

    :param argv: the arguments (default: ``sys.argv[1:]``)
    :return: the exit status
    """
    args = build_parser().parse_args(argv)
    if getattr(args, "workers", None) is not None and args.workers < 1:
        build_parser().error("--workers must be >= 1")
    start = time.perf_counter()
    previous_handler = signal.signal(signal.SIGTERM, _interrupt)
    try:  # the heavy imports only once the arguments are fine
        if args.command == "prior-quality":
            done = _prior_quality(args)
        elif args.command == "tune":
            from sb3_metashape.experiments.tuning import tune

            record = tune(args.domain, args.scale, args.out, args.seeds, args.workers, args.backend,
                          args.ray_address, args.torch_threads, args.verbose, args.progress, args.config_file,
                          args.method, args.meta_out, args.case, dict(args.grid) if args.grid else None)
            done = (f"{args.domain} ({args.scale}, {record['settings_key']}): {len(record['candidates'])} candidates, "
                    f"best "
                    f"{record['candidates'][0]['id']}; see {args.out}/TUNING.md")
        else:
            from sb3_metashape.experiments.report import seeds_text
            from sb3_metashape.experiments.sweep import reproduce

            summary = reproduce(args.domain, args.case, args.scale, args.seeds,
                                _methods(args.methods) if args.methods else None, args.out, args.workers,
                                args.backend, args.ray_address, args.torch_threads, args.verbose, args.progress,
                                args.config_file, args.meta_out, args.agent_settings)
            coverage = summary["coverage"]
            done = (f"{args.domain}/{args.case} ({args.scale}): {len(summary['methods'])} methods, seeds "
                    f"{seeds_text(coverage['seeds'])} in ({'complete' if coverage['complete'] else 'partial'}); "
                    f"see {args.out}/REPORT.md")
    except (ValueError, RuntimeError, FileNotFoundError) as exc:
        # bad config, folder or prior file, stale results, counts mismatch, failed job
        if getattr(args, "verbose", 0):
            traceback.print_exc()
        print(f"sb3-metashape: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("sb3-metashape: stopped; every finished job is recorded, and the same command resumes",
              file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous_handler)
    print(f"{done} ({time.perf_counter() - start:.1f} s)", file=sys.stderr)
    return 0
