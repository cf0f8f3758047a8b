"""The on-policy baselines against meta-training budget (section 5.3: "they do catch up when we train them for much
longer"): meta-test return of POLICY-BASED MAML, NORML and LIRPG-META after 1x, 5x and 20x OURS' meta-training env
steps and updates on CartPoles, with OURS (and NO SHAPING) at the same meta-test counts as lines.

    python benchmarks/onpolicy_budget.py --seeds 0-4 --multiples 1,5,20 --n-tasks 2 --workers 2 \\
        --out runs/onpolicy_budget --report docs/results/onpolicy_budget

Each (on-policy method, seed) meta-trains once, to the largest multiple of the ``meta`` budget of ``--scale``,
saving its model as the run passes each multiple: these methods have no schedule that depends on the run's length,
so the model saved at m x is the model a run of m x ends with. OURS meta-trains at 1x. Every saved model is then
meta-tested by the runner's ``meta_test`` on the seed's first ``--n-tasks`` meta-test tasks (POLICY-BASED MAML and
NORML in the adaptation case, LIRPG-META in the shaping case; OURS in both; NO SHAPING in the shaping case), with the
config's meta-test settings (POLICY-BASED MAML's and NORML's own step size too, ``test.method_agents``, tuned at 1x).
Every job writes a file when it finishes, with a key of its meta-test settings (the runner's job key, the model left
out), and is not run again while that key holds. Writes ``results.json`` under ``--out`` and, with ``--report
DIR``, ``DIR/README.md`` (the table) and ``DIR/onpolicy_budget.png``.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_metashape.common.files import atomic_write_text
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.experiments.cli import parse_seeds
from sb3_metashape.experiments.config import load_config
from sb3_metashape.experiments.domains import get_domain
from sb3_metashape.experiments.evaluation import meta_test
from sb3_metashape.experiments.methods import MODEL_FILE, get_method
from sb3_metashape.experiments.runner import META_TEST, Job
from sb3_metashape.experiments.stats import Curves, auc

DOMAIN = "cartpoles"
ON_POLICY = {"policy_maml": "adaptation", "norml": "adaptation", "lirpg_meta": "shaping"}
REFERENCES = {"ours": ("adaptation", "shaping"), "no_shaping": ("shaping",)}


class SaveAtBudgets(BaseCallback):
    """Save the model as ``<m>x/model.zip`` in ``folder`` once it has finished the iteration that reached each
    ``m x base`` env steps (at the next iteration's first step; the last one after ``learn``), with its counts.
    ``base`` must be a whole number of iterations, so that each multiple ends one."""

    def __init__(self, base: int, multiples: list[int], folder: Path) -> None:
        super().__init__()
        self.base, self.pending, self.folder = base, sorted(multiples), folder
        self.saved: list[dict[str, Any]] = []

    def _on_training_start(self) -> None:
        iteration = self.model.meta_batch_size * self.model.steps_per_task
        if self.base % iteration:
            raise ValueError(f"the budget {self.base} is not a whole number of iterations of {iteration} env steps")

    def save(self, multiple: int) -> None:
        self.model.save(_mkdir(self.folder / f"{multiple}x") / MODEL_FILE)
        finished = self.model.meta_iterations * self.model.meta_batch_size * self.model.steps_per_task
        self.saved.append({"multiple": multiple, "env_steps": finished, "updates": self.model._n_updates})
        self.pending.remove(multiple)

    def _on_step(self) -> bool:
        while self.pending and self.num_timesteps > self.pending[0] * self.base:
            self.save(self.pending[0])
        return True


def _context(seed: int, scale: str) -> tuple[Any, Any, tuple[int, ...]]:
    """The job's context, the seed's meta-training split and its meta-test task indices (the runner's split)."""
    config = load_config(DOMAIN, scale)
    ctx = get_domain(DOMAIN).context(config, seed)
    train, test = ctx.distribution.split(config["split"]["n_train"], config["split"]["n_test"], seed=seed)
    return ctx, train, tuple(task.index for task in test)


def meta_train(method: str, seed: int, scale: str, multiples: list[int], folder: Path) -> list[dict[str, Any]]:
    """Meta-train ``method`` on ``seed``'s split to the largest multiple, saving the model at each; what was saved."""
    ctx, train, _ = _context(seed, scale)
    base = ctx.config["meta"]["total_timesteps"]
    training = get_method(method).meta_train
    if method in ON_POLICY:
        callback = SaveAtBudgets(base, multiples, folder)
        training.model(ctx, train).learn(max(multiples) * base, callback=callback)
        for multiple in list(callback.pending):
            callback.save(multiple)
        saved = callback.saved
    else:  # OURS, once, at the config's budget
        trained = training(ctx, train, _mkdir(folder / "1x"))
        saved = [{"multiple": 1, "env_steps": trained.env_steps, "updates": trained.updates}]
    atomic_write_text(folder / "budgets.json", json.dumps(saved, indent=1))
    return saved


def _mkdir(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def settings_key(method: str, case: str, seed: int, task_index: int, scale: str) -> str:
    """The key of the runner's meta-test job with these settings and no meta-training (what the row depends on besides
    the model).

    :param method: registry name
    :param case: ``"adaptation"`` or ``"shaping"``
    :param seed: the seed
    :param task_index: the meta-test task
    :param scale: the config block
    """
    return Job(META_TEST, DOMAIN, method, seed, load_config(DOMAIN, scale), case=case, task_index=task_index).key


def _is_current(path: Path, key: str) -> bool:
    return path.exists() and json.loads(path.read_text()).get("key") == key


def meta_test_job(method: str, case: str, seed: int, multiple: int, task_index: int, scale: str, meta: Path | None,
                  path: Path) -> dict[str, Any]:
    """Meta-test one saved model (or NO SHAPING) on one task; the row, also written to ``path``."""
    set_torch_threads(1)
    ctx, _, _ = _context(seed, scale)
    curve = meta_test(get_method(method), ctx, case, task_index, None if meta is None else meta / f"{multiple}x")
    row = {"method": method, "case": case, "seed": seed, "multiple": multiple, "task": task_index,
           "key": settings_key(method, case, seed, task_index, scale),
           "env_steps": curve["env_steps"], "updates": curve["updates"], "start_return": curve["returns"][0],
           "final_return": curve["returns"][-1],
           "auc": float(auc(Curves(np.asarray(curve["gradient_steps"]), np.asarray(curve["returns"])[None, None],
                                   (seed,), np.asarray([[task_index]])))[0, 0])}
    atomic_write_text(path, json.dumps(row))
    return row


def _meta_job(args: tuple[str, int, str, list[int], Path]) -> list[dict[str, Any]]:
    set_torch_threads(1)
    return meta_train(*args)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", nargs="+", default=list(ON_POLICY), choices=list(ON_POLICY))
    parser.add_argument("--seeds", default="0-4")
    parser.add_argument("--multiples", default="1,5,20", help="of the meta budget of --scale, comma-separated")
    parser.add_argument("--scale", default="small")
    parser.add_argument("--n-tasks", type=int, default=2, help="meta-test tasks per seed")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("runs/onpolicy_budget"))
    parser.add_argument("--report", type=Path, default=None, help="write README.md and onpolicy_budget.png here")
    args = parser.parse_args()
    multiples = sorted(int(m) for m in args.multiples.split(","))
    seeds = parse_seeds(args.seeds)
    cases = sorted({ON_POLICY[m] for m in args.methods})
    references = {name: [c for c in ref_cases if c in cases] for name, ref_cases in REFERENCES.items()}
    meta_methods = [*args.methods, "ours"]

    with ProcessPoolExecutor(args.workers) as pool:
        pending = [(m, s, args.scale, multiples if m in ON_POLICY else [1], args.out / "meta" / m / f"seed{s}")
                   for m in meta_methods for s in seeds
                   if not (args.out / "meta" / m / f"seed{s}" / "budgets.json").exists()]
        for job, saved in zip(pending, pool.map(_meta_job, pending)):
            print(json.dumps({"meta": job[0], "seed": job[1], "saved": saved}), flush=True)
        jobs = []
        for seed in seeds:
            tasks = _context(seed, args.scale)[2][: args.n_tasks]
            for method in meta_methods + ["no_shaping"]:
                method_cases = [ON_POLICY[method]] if method in ON_POLICY else references.get(method, [])
                meta = None if method == "no_shaping" else args.out / "meta" / method / f"seed{seed}"
                for case in method_cases:
                    for multiple in (multiples if method in ON_POLICY else [1]):
                        folder = args.out / "test" / method / case / f"seed{seed}" / f"{multiple}x"
                        jobs += [(method, case, seed, multiple, task, args.scale, meta, folder / f"task{task}.json")
                                 for task in tasks]
        todo = [job for job in jobs if not _is_current(job[-1], settings_key(*job[:3], job[4], job[5]))]
        futures = [pool.submit(meta_test_job, *job) for job in todo]
        for future in futures:
            row = future.result()
            print(json.dumps(row), flush=True)
    rows = [json.loads(job[-1].read_text()) for job in jobs]
    record = {"command": "python benchmarks/onpolicy_budget.py " + " ".join(_argv(args)), "seeds": seeds,
              "multiples": multiples, "n_tasks": args.n_tasks, "scale": args.scale,
              "meta": load_config(DOMAIN, args.scale)["meta"],
              "method_agents": load_config(DOMAIN, args.scale)["test"].get("method_agents", {}), "rows": rows}
    atomic_write_text(args.out / "results.json", json.dumps(record, indent=1))
    if args.report is not None:
        write_report(record, args.report)


def _argv(args: argparse.Namespace) -> list[str]:
    parts = ["--methods", *args.methods, "--seeds", args.seeds, "--multiples", args.multiples, "--scale", args.scale,
             "--n-tasks", str(args.n_tasks), "--workers", str(args.workers), "--out", str(args.out)]
    return parts + (["--report", str(args.report)] if args.report is not None else [])


def write_report(record: dict[str, Any], folder: Path) -> None:
    """``README.md`` (per method, case and multiple: the median and IQR over tasks and seeds of the final return and
    the AUC) and the figure (final return against the multiple; OURS and NO SHAPING as lines)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    groups: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    for row in record["rows"]:
        groups.setdefault((row["method"], row["case"], row["multiple"]), []).append(row)

    def cell(values: list[float]) -> str:
        q1, median, q3 = np.percentile(values, [25, 50, 75])
        return f"{median:.1f} [{q1:.1f}, {q3:.1f}]"

    lines = ["# On-policy baselines against meta-training budget (CartPoles)", "",
             f"Produced by `{record['command']}`.", "",
             f"Median [IQR] over seeds {record['seeds']} x the first {record['n_tasks']} meta-test tasks of each seed. "
             f"Multiples of the `{record['scale']}` meta budget `{json.dumps(record['meta'])}`; OURS and NO SHAPING at "
             "1x (NO SHAPING does not meta-train). Meta-testing: the runner's, the same counts for every method, with "
             f"the methods' own settings `test.method_agents` = `{json.dumps(record.get('method_agents', {}))}` at "
             "every multiple.", "",
             "Start: the return before the first meta-test update.", "",
             "| method | case | meta budget | meta env steps | start | final return | AUC |", "|---|---|---|---|---|---|---|"]
    for (method, case, multiple), rows in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0], kv[0][2])):
        lines.append(f"| {method} | {case} | {multiple}x | {multiple * record['meta']['total_timesteps']} | "
                     f"{cell([r['start_return'] for r in rows])} | {cell([r['final_return'] for r in rows])} | "
                     f"{cell([r['auc'] for r in rows])} |")
    (folder / "README.md").write_text("\n".join(lines) + "\n")

    cases = sorted({case for _, case, _ in groups})
    figure, axes = plt.subplots(1, len(cases), figsize=(4.5 * len(cases), 3.5), squeeze=False)
    for axis, case in zip(axes[0], cases):
        for method in dict.fromkeys(m for m, c, _ in groups if c == case):
            multiples = sorted(m for (name, c, m) in groups if name == method and c == case)
            finals = [[r["final_return"] for r in groups[method, case, m]] for m in multiples]
            if method in ON_POLICY:
                axis.plot(multiples, [np.median(f) for f in finals], marker="o", label=method)
                axis.fill_between(multiples, [np.percentile(f, 25) for f in finals],
                                  [np.percentile(f, 75) for f in finals], alpha=0.2)
            else:
                axis.axhline(float(np.median(finals[0])), linestyle="--",
                             color="black" if method == "ours" else "grey", label=f"{method} (1x)")
        axis.set_xscale("log")
        axis.set_xlabel("meta-training budget (x OURS')")
        axis.set_ylabel("final meta-test return")
        axis.set_title(case)
        axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(folder / "onpolicy_budget.png", dpi=120)
    plt.close(figure)


if __name__ == "__main__":
    main()
