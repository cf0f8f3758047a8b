"""Wall time of MetaDQN against the naive-averaging baseline with the same env interactions, updates and batch
sizes, on CartPoles and GridMazes, at Algorithm 1's own setting and at the package default, side by side.

    python benchmarks/meta_overhead.py                 # both domains, both settings
    python benchmarks/meta_overhead.py --domain cartpoles --timesteps 50000 --repeats 5
    python benchmarks/meta_overhead.py --first-order      # first-order MAML (the default is second order)
    python benchmarks/meta_overhead.py --meta-gradient loop   # the reference form of the meta-gradient
    python benchmarks/meta_overhead.py --settings 50:10 50:1 200:1 --updates 50 --csv sweep.csv --plot sweep.png

A setting ``STEPS:UPDATES`` is ``steps_per_task`` env steps in each task of an iteration and ``gradient_steps``
updates per iteration, so ``meta_batch_size * STEPS / UPDATES`` env steps per update. Algorithm 1 as the paper writes
it takes one meta-update per meta-iteration, ``50:1`` (500 env steps per update with 10 tasks); the package default
is ``50:10`` (50 env steps per update). The targets for the wall ratio (1.05x on CartPoles, 1.2x on GridMazes) are
judged at Algorithm 1's setting only.

Prints, per domain and setting, each method's median wall time, env steps/s, updates/s and time per update, and the
ratio MetaDQN / naive averaging two ways: the median of the ratios of interleaved pairs (so that background load hits
both alike) and the ratio of each method's fastest run (the least disturbed: other processes only add time to these
deterministic runs). Then the share of naive averaging's time spent in updates and how much more a MetaDQN update
costs (the wall ratio is ``1 + share * (update cost ratio - 1)``, the rest of the run being the same for both).
Last, one table of the ratios with the settings side by side.

``--csv`` appends a row per domain and setting as each finishes (a rerun skips the jobs already there: same domain,
setting, meta-batch size, run length, order and form of the meta-gradient and repeats; so an interrupted sweep
resumes), and ``--plot`` draws the ratio against env steps per update.
"""

from __future__ import annotations

import argparse
import csv
import inspect
import math
import statistics
import time
import typing
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from sb3_metashape import MetaDQN, NaiveAveragingDQN
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.meta_dqn.meta_dqn import META_LOSSES
from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN
from sb3_metashape.tasks import CartPoles, GridMazes, TaskSampler

DOMAINS: dict[str, tuple[type[TaskSampler], str]] = {"cartpoles": (CartPoles, "MlpPolicy"),
                                                     "mazes": (GridMazes, "CnnPolicy")}
#: the targets for the wall ratio MetaDQN / naive averaging, at :data:`ALGORITHM_1_SETTING`
TARGETS = {"cartpoles": 1.05, "mazes": 1.2}
# MetaDQN's defaults are those of MultiTaskDQN, which it passes its keyword arguments on to
_DEFAULTS = {name: p.default for name, p in inspect.signature(MultiTaskDQN.__init__).parameters.items()}
#: MetaDQN's default ``(steps_per_task, gradient_steps)``
DEFAULT_SETTING = (_DEFAULTS["steps_per_task"], _DEFAULTS["gradient_steps"])
#: Algorithm 1's own ``(steps_per_task, gradient_steps)``: one meta-update per meta-iteration
ALGORITHM_1_SETTING = (_DEFAULTS["steps_per_task"], 1)


@dataclass
class Run:
    """One timed ``learn``: wall seconds, the part spent in the updates (``train``), env steps and updates."""

    wall: float
    updates_wall: float
    steps: int
    updates: int


@dataclass(frozen=True)
class Job:
    """What one measurement is of: a ``--csv`` row with the same job is not measured again.

    :param domain: a key of :data:`DOMAINS`
    :param steps_per_task: env steps in each task of an iteration
    :param gradient_steps: updates per iteration
    :param meta_batch_size: tasks per iteration
    :param env_steps: env steps of each run (whole iterations)
    :param first_order: first-order MAML for MetaDQN
    :param meta_gradient: MetaDQN's form of the meta-gradient
    :param repeats: interleaved runs of each method
    """

    domain: str
    steps_per_task: int
    gradient_steps: int
    meta_batch_size: int
    env_steps: int
    first_order: bool
    meta_gradient: str
    repeats: int

    def job(self) -> Job:
        """The job alone (of a :class:`Result`, without its measurements)."""
        return Job(**{field.name: getattr(self, field.name) for field in fields(Job)})


@dataclass(frozen=True)
class Result(Job):
    """A measured job: a row of the ``--csv`` file. Times are medians over the repeats; the ratios and the update
    cost are medians of the interleaved pairs' ratios, except ``ratio_fastest_runs``."""

    updates: int
    env_steps_per_update: float
    meta_seconds: float
    naive_seconds: float
    meta_update_ms: float
    naive_update_ms: float
    ratio_median_of_pairs: float
    ratio_fastest_runs: float
    naive_update_share: float
    update_cost_ratio: float


def timed_run(cls: type[MultiTaskDQN], policy: str, train: TaskSampler, timesteps: int,
              settings: dict, meta_settings: dict) -> Run:
    model = cls(policy, train, seed=0, device="cpu", **settings, **(meta_settings if cls is MetaDQN else {}))
    update_seconds = 0.0
    update = model.train

    def timed_update(gradient_steps: int, batch_size: int) -> None:
        nonlocal update_seconds
        start = time.perf_counter()
        update(gradient_steps, batch_size)
        update_seconds += time.perf_counter() - start

    model.train = timed_update  # type: ignore[method-assign]
    start = time.perf_counter()
    model.learn(timesteps)
    return Run(time.perf_counter() - start, update_seconds, model.num_timesteps, model._n_updates)


def plan(domain: str, steps_per_task: int, gradient_steps: int, args: argparse.Namespace) -> Job:
    """The job of one domain at one setting, sized by ``--updates`` or ``--timesteps`` (rounded up to whole
    iterations, as ``learn`` runs them).

    :param domain: a key of :data:`DOMAINS`
    :param steps_per_task: env steps in each task of an iteration
    :param gradient_steps: updates per iteration
    :param args: the command line
    """
    per_iteration = args.meta_batch_size * steps_per_task
    if args.updates is not None:
        iterations = math.ceil(args.updates / gradient_steps)
    else:
        iterations = math.ceil(args.timesteps / per_iteration)
    return Job(domain, steps_per_task, gradient_steps, args.meta_batch_size, iterations * per_iteration,
               args.first_order, args.meta_gradient, args.repeats)


def measure(job: Job) -> Result:
    """Interleaved timed runs of both methods, after one untimed warm-up run of each; prints them and returns the
    summary.

    :param job: what to measure
    """
    distribution, policy = DOMAINS[job.domain]
    train, _ = distribution().split(100, 1, seed=0)
    settings = {"meta_batch_size": job.meta_batch_size, "steps_per_task": job.steps_per_task,
                "gradient_steps": job.gradient_steps, "batch_size": 32}
    meta_settings = {"first_order": job.first_order, "meta_gradient": job.meta_gradient}
    name = job.domain
    print(f"{name}: {settings}, MetaDQN {meta_settings}, {job.env_steps} env steps, {job.repeats} interleaved repeats")
    runs: dict[str, list[Run]] = {"MetaDQN": [], "NaiveAveragingDQN": []}
    for cls in (MetaDQN, NaiveAveragingDQN):  # warm-up: first calls, allocator, oneDNN primitives
        timed_run(cls, policy, train, job.meta_batch_size * job.steps_per_task, settings, meta_settings)
    for _ in range(job.repeats):
        for cls in (MetaDQN, NaiveAveragingDQN):
            runs[cls.__name__].append(timed_run(cls, policy, train, job.env_steps, settings, meta_settings))
    counts = {method: {(run.steps, run.updates) for run in method_runs} for method, method_runs in runs.items()}
    steps, updates = runs["MetaDQN"][0].steps, runs["MetaDQN"][0].updates
    assert counts["MetaDQN"] == counts["NaiveAveragingDQN"] == {(job.env_steps, updates)} and updates, counts
    walls, update_ms = {}, {}
    for method, method_runs in runs.items():
        walls[method] = statistics.median(run.wall for run in method_runs)
        update_ms[method] = statistics.median(run.updates_wall for run in method_runs) / updates * 1e3
        print(f"{name:<10} {method:<18} {walls[method]:7.2f} s  {steps / walls[method]:9.0f} env steps/s  "
              f"{updates / walls[method]:7.1f} updates/s  {update_ms[method]:6.2f} ms per update")
    meta, naive = runs["MetaDQN"], runs["NaiveAveragingDQN"]
    ratio = statistics.median(m.wall / n.wall for m, n in zip(meta, naive))
    fastest = min(run.wall for run in meta) / min(run.wall for run in naive)
    judged = (job.steps_per_task, job.gradient_steps) == ALGORITHM_1_SETTING
    verdict = f"; target <= {TARGETS[name]}x: {'ok' if fastest <= TARGETS[name] else 'MISSED'}" if judged else ""
    print(f"{name:<10} ratio MetaDQN / naive averaging: {ratio:.2f}x median of pairs, {fastest:.2f}x fastest runs "
          f"({steps} env steps, {updates} updates each{verdict})")
    share = statistics.median(run.updates_wall / run.wall for run in naive)
    update_ratio = statistics.median(m.updates_wall / n.updates_wall for m, n in zip(meta, naive))
    print(f"{name:<10} updates: {share:.0%} of naive averaging's time; a MetaDQN update costs {update_ratio:.2f}x "
          "a naive one (median of pairs)")
    return Result(**asdict(job), updates=updates, env_steps_per_update=steps / updates,
                  meta_seconds=walls["MetaDQN"], naive_seconds=walls["NaiveAveragingDQN"],
                  meta_update_ms=update_ms["MetaDQN"], naive_update_ms=update_ms["NaiveAveragingDQN"],
                  ratio_median_of_pairs=ratio, ratio_fastest_runs=fastest, naive_update_share=share,
                  update_cost_ratio=update_ratio)


def summary(results: list[Result], settings: list[tuple[int, int]]) -> str:
    """A markdown table of the wall ratios, a row per domain and a column per setting, with the target at
    Algorithm 1's setting.

    :param results: the measured rows (one per domain and setting)
    :param settings: the settings, in the order of the columns
    """
    def name(setting: tuple[int, int]) -> str:
        steps, updates = setting
        role = {ALGORITHM_1_SETTING: "Algorithm 1", DEFAULT_SETTING: "package default"}.get(setting)
        return f"{steps}:{updates}" + (f" ({role})" if role else "")

    by_key = {(r.domain, r.steps_per_task, r.gradient_steps): r for r in results}
    header = ["domain", *(f"{name(setting)}: median of pairs / fastest runs" for setting in settings)]
    if ALGORITHM_1_SETTING in settings:
        header.append("target at Algorithm 1's setting (fastest runs)")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for domain in sorted({r.domain for r in results}):
        cells = [domain]
        for steps, updates in settings:
            row = by_key.get((domain, steps, updates))
            cells.append("-" if row is None else f"{row.ratio_median_of_pairs:.2f}x / {row.ratio_fastest_runs:.2f}x")
        if ALGORITHM_1_SETTING in settings:
            row = by_key.get((domain, *ALGORITHM_1_SETTING))
            met = "" if row is None else (" met" if row.ratio_fastest_runs <= TARGETS[domain] else " missed")
            cells.append(f"<= {TARGETS[domain]}x{met}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _bool(text: str) -> bool:
    if text not in ("True", "False"):
        raise ValueError(f"{text!r} is not True or False")
    return text == "True"


def read_results(path: Path) -> list[Result]:
    """The rows of a ``--csv`` file (none if it does not exist yet or is empty).

    :param path: the file
    :raises ValueError: a row that lacks a column or holds a value of the wrong type
    """
    if not path.exists():
        return []
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    parsers = {int: int, float: float, bool: _bool, str: str}
    types = typing.get_type_hints(Result)
    try:
        return [Result(**{field.name: parsers[types[field.name]](row[field.name]) for field in fields(Result)})
                for row in rows]
    except (KeyError, TypeError, ValueError) as exc:  # a missing column; a short row (None); a garbled value
        raise ValueError(f"{path} is not a results file of this benchmark (a row lacks or garbles {exc})") from exc


def append_result(path: Path, result: Result) -> None:
    """Append one row, with the header if the file is new (or empty).

    :param path: the file
    :param result: the row
    """
    new = not path.exists() or path.stat().st_size == 0
    with open(path, "a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=[field.name for field in fields(Result)])
        if new:
            writer.writeheader()
        writer.writerow({name: round(value, 6) if isinstance(value, float) else value
                         for name, value in asdict(result).items()})


def plot(results: list[Result], path: Path) -> None:
    """The ratio (median of pairs, and fastest runs) against env steps per update, with each domain's target and
    MetaDQN's default setting.

    :param results: the rows; one line for each domain, order and form of the meta-gradient and meta-batch size
    :param path: the PNG to write
    :raises ValueError: no rows
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    colors = {"cartpoles": "tab:blue", "mazes": "tab:red"}
    if not results:
        raise ValueError("no results to plot")
    lines: dict[tuple[str, bool, str, int], list[Result]] = {}
    for result in sorted(results, key=lambda r: r.env_steps_per_update):
        lines.setdefault((result.domain, result.first_order, result.meta_gradient, result.meta_batch_size),
                         []).append(result)
    meta_batch_sizes = {result.meta_batch_size for result in results}
    for (domain, first_order, form, meta_batch_size), rows in lines.items():
        x = [row.env_steps_per_update for row in rows]
        style = {"color": colors.get(domain), "linestyle": ":" if first_order else "-"}
        label = f"{domain}{', first order' if first_order else ''}{'' if form == 'vmap' else ', ' + form}"
        if len(meta_batch_sizes) > 1:
            label += f", {meta_batch_size} tasks per iteration"
        ax.plot(x, [row.ratio_median_of_pairs for row in rows], marker="o", label=f"{label}: median of pairs",
                **style)
        ax.plot(x, [row.ratio_fastest_runs for row in rows], marker="x", linewidth=0, color=style["color"],
                label=f"{label}: fastest runs")
    for domain in sorted({result.domain for result in results}):
        ax.axhline(TARGETS[domain], color=colors.get(domain), linestyle="--", linewidth=0.8,
                   label=f"{domain} target {TARGETS[domain]}x (at Algorithm 1's setting)")
    for (steps, updates), what, style in ((DEFAULT_SETTING, "package default", ":"),
                                          (ALGORITHM_1_SETTING, "Algorithm 1", "-.")):
        ax.axvline(_DEFAULTS["meta_batch_size"] * steps / updates, color="gray", linestyle=style, linewidth=1,
                   label=f"{what} ({steps}:{updates})")
    ax.set_xscale("log")
    ax.set_xlabel("env steps per update (meta_batch_size x steps_per_task / gradient_steps)")
    ax.set_ylabel("wall time, MetaDQN / naive averaging")
    ax.set_title("Meta-training overhead against the updates' share of a run")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


def _setting(text: str) -> tuple[int, int]:
    """``"STEPS:UPDATES"`` as ``(steps_per_task, gradient_steps)``, both at least 1."""
    try:
        steps, updates = (int(part) for part in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"a setting is STEPS_PER_TASK:GRADIENT_STEPS, e.g. 50:10; got {text!r}") from None
    if steps < 1 or updates < 1:
        raise argparse.ArgumentTypeError(f"both parts of a setting must be >= 1, got {text!r}")
    return steps, updates


def _positive(text: str) -> int:
    """A whole number of at least 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--domain", choices=[*DOMAINS, "all"], default="all")
    parser.add_argument("--settings", type=_setting, nargs="+", default=[ALGORITHM_1_SETTING, DEFAULT_SETTING],
                        metavar="STEPS:UPDATES", help="steps_per_task:gradient_steps pairs (default: Algorithm 1's, "
                        f"{ALGORITHM_1_SETTING[0]}:{ALGORITHM_1_SETTING[1]}, and the package default, "
                        f"{DEFAULT_SETTING[0]}:{DEFAULT_SETTING[1]})")
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--timesteps", type=_positive, default=20_000, help="env steps of each run")
    size.add_argument("--updates", type=_positive, help="instead of --timesteps: enough iterations for this many "
                      "updates")
    parser.add_argument("--repeats", type=_positive, default=3)
    parser.add_argument("--meta-batch-size", type=_positive, default=_DEFAULTS["meta_batch_size"])
    parser.add_argument("--first-order", action="store_true", help="first-order MAML for MetaDQN")
    parser.add_argument("--meta-gradient", choices=sorted(META_LOSSES), default="vmap",
                        help="MetaDQN's form of the meta-gradient")
    parser.add_argument("--csv", type=Path, help="append a row per domain and setting; rows already there are kept")
    parser.add_argument("--plot", type=Path, help="draw every row of --csv (or of this run) into this PNG")
    args = parser.parse_args()
    set_torch_threads()
    results = read_results(args.csv) if args.csv else []
    measured = {result.job(): result for result in results}
    these = []
    for name in DOMAINS if args.domain == "all" else [args.domain]:
        for steps_per_task, gradient_steps in args.settings:
            job = plan(name, steps_per_task, gradient_steps, args)
            if job in measured:
                print(f"{name}: {steps_per_task}:{gradient_steps} is in {args.csv} already")
                these.append(measured[job])
                continue
            result = measure(job)
            results.append(result)
            these.append(result)
            if args.csv:
                append_result(args.csv, result)
    print(summary(these, args.settings))
    if args.plot:
        plot(results, args.plot)


if __name__ == "__main__":
    main()
