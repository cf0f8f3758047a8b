"""Prior quality against meta-training budget (Figure 2 as numbers): Spearman and MAE of each method's ``V_theta``
with the true ``V*`` of unseen mazes, after 25k ... 500k env steps of meta-training.

    python benchmarks/prior_budget.py --methods ours naive_averaging mddqn --seeds 0-2 \\
        --budgets 25000,50000,100000,200000,500000 --out runs/prior_budget --report docs/results/prior_budget

Each (method, seed) meta-trains once with the config's ``meta`` block at ``--scale`` (``total_timesteps`` replaced
by the largest budget; ``--set key=value`` overrides a key of that block) on the seed's meta-training split, saving
its prior when it passes each budget: the prior after ``b`` env steps of one run of the largest budget (its
exploration schedule is that run's). The priors are scored by :mod:`sb3_metashape.experiments.prior_quality` on the
seed's first ``--n-tasks`` meta-test maps, next to a randomly initialised MD3QN of the same architecture (the floor).
Every (method, seed) still to run is meta-trained first, then all priors are scored; ``--workers N`` meta-trains N
pairs at a time, each in a process of its own with one torch thread. A finished (method, seed) is not run again; an
interrupted one starts over. Writes ``results.json`` under ``--out``
and, with ``--report DIR``, ``DIR/README.md`` (the table) and ``DIR/prior_budget.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from stable_baselines3.common.callbacks import BaseCallback

from sb3_metashape.common.files import atomic_write_text
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.experiments.cli import parse_seeds
from sb3_metashape.experiments.config import load_config
from sb3_metashape.experiments.domains import get_domain
from sb3_metashape.experiments.methods import MultiTaskMetaTraining, get_method
from sb3_metashape.experiments.prior_quality import meta_test_tasks, prior_quality, reference_values
from sb3_metashape.shaping.potentials import RandomNetworkPotential
from sb3_metashape.shaping.prior import Prior

DOMAIN = "mazes"
RANDOM = "random_network"


class SavePriorAtBudgets(BaseCallback):
    """Save the model's prior as ``prior_<b>.pt`` in ``folder`` when its env steps first reach each budget ``b``."""

    def __init__(self, budgets: list[int], folder: Path) -> None:
        super().__init__()
        self.budgets, self.folder = sorted(budgets), folder
        self.start = time.perf_counter()
        self.saved: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        while len(self.saved) < len(self.budgets) and self.num_timesteps >= self.budgets[len(self.saved)]:
            budget = self.budgets[len(self.saved)]
            self.model.save_prior(self.folder / f"prior_{budget}.pt")
            self.saved.append({"budget": budget, "updates": self.model._n_updates,
                               "wall_s": round(time.perf_counter() - self.start, 1)})
        return True


def prior_training(method: str) -> MultiTaskMetaTraining:
    """How ``method`` meta-trains; a clear exit for a method that saves no prior."""
    training = get_method(method).meta_train
    if not isinstance(training, MultiTaskMetaTraining):
        raise SystemExit(f"{method!r} saves no prior (choose from ours, naive_averaging, mddqn)")
    return training


def meta_train(method: str, seed: int, config: dict[str, Any], budgets: list[int], folder: Path) -> None:
    """Meta-train ``method`` on ``seed``'s split, saving its prior at each budget and the budgets' counts and times
    (``budgets.json``, written last)."""
    training = prior_training(method)
    ctx = get_domain(DOMAIN).context(config, seed)
    train, _ = ctx.distribution.split(config["split"]["n_train"], config["split"]["n_test"], seed=seed)
    folder.mkdir(parents=True, exist_ok=True)
    callback = SavePriorAtBudgets(budgets, folder)
    training.model(ctx, train).learn(max(budgets), callback=callback)
    atomic_write_text(folder / "budgets.json", json.dumps(callback.saved, indent=1))


def score(prior: Any, tasks: list, references: list) -> dict[str, Any]:
    """The pooled rows and the summary of ``prior`` on ``tasks``."""
    return prior_quality(prior, tasks, DOMAIN, references)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", nargs="+", default=["ours", "naive_averaging", "mddqn"])
    parser.add_argument("--seeds", default="0-2")
    parser.add_argument("--budgets", default="25000,50000,100000,200000,500000", help="env steps, comma-separated")
    parser.add_argument("--scale", default="paper", help="the config block whose meta section is used")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="override a key of the meta block")
    parser.add_argument("--n-tasks", type=int, default=40, help="unseen maps per seed")
    parser.add_argument("--out", type=Path, default=Path("runs/prior_budget"))
    parser.add_argument("--report", type=Path, default=None, help="write README.md and prior_budget.png here")
    parser.add_argument("--workers", type=int, default=1, help="(method, seed) meta-trainings run at a time")
    args = parser.parse_args()
    set_torch_threads(1)
    budgets = sorted(int(b) for b in args.budgets.split(","))
    config = load_config(DOMAIN, args.scale)
    overrides = {key: yaml.safe_load(value) for key, value in (item.split("=", 1) for item in args.set)}
    config["meta"] = {**config["meta"], **overrides, "total_timesteps": max(budgets)}
    seeds = parse_seeds(args.seeds)
    for method in args.methods:  # before any job is queued
        prior_training(method)

    folders = {(method, seed): args.out / method / f"seed{seed}" for seed in seeds for method in args.methods}
    pending = [key for key, folder in folders.items() if not (folder / "budgets.json").exists()]
    with ProcessPoolExecutor(args.workers) as pool:  # every prior first, then the scores
        runs = [pool.submit(meta_train, *key, config, budgets, folders[key]) for key in pending]
        for (method, seed), run in zip(pending, runs):
            run.result()
            print(f"meta-trained {method}, seed {seed}, to {max(budgets)} env steps", flush=True)

    distribution = get_domain(DOMAIN).make_distribution(config["distribution"])
    rows = []
    for seed in seeds:
        tasks = meta_test_tasks(DOMAIN, args.scale, seed, args.n_tasks)
        references = reference_values(tasks, DOMAIN)
        floor = RandomNetworkPotential(distribution.observation_space, seed=seed, **distribution.policy_kwargs)
        rows.append({"method": RANDOM, "seed": seed, "budget": 0, **score(floor, tasks, references)["summary"]})
        for method in args.methods:
            folder = folders[method, seed]
            for entry in json.loads((folder / "budgets.json").read_text()):
                prior = Prior.load(folder / f"prior_{entry['budget']}.pt")
                rows.append({"method": method, "seed": seed, **entry, **score(prior, tasks, references)["summary"]})
                print(json.dumps({k: rows[-1][k] for k in ("method", "seed", "budget", "wall_s")}
                                 | {"spearman": rows[-1]["spearman"]["median"], "mae": rows[-1]["mae"]["median"]}),
                      flush=True)
    record = {"command": "python benchmarks/prior_budget.py " + " ".join(_argv(args)), "meta": config["meta"],
              "seeds": seeds, "n_tasks": args.n_tasks, "budgets": budgets, "rows": rows}
    atomic_write_text(args.out / "results.json", json.dumps(record, indent=1))
    if args.report is not None:
        write_report(record, args.report)


def _argv(args: argparse.Namespace) -> list[str]:
    parts = ["--methods", *args.methods, "--seeds", args.seeds, "--budgets", args.budgets, "--scale", args.scale,
             "--n-tasks", str(args.n_tasks), "--out", str(args.out), "--workers", str(args.workers)]
    if args.set:
        parts += ["--set", *args.set]
    if args.report is not None:
        parts += ["--report", str(args.report)]
    return parts


def write_report(record: dict[str, Any], folder: Path) -> None:
    """``README.md`` (per method and budget: the median over seeds of each seed's median Spearman and MAE) and the
    figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    methods = list(dict.fromkeys(row["method"] for row in record["rows"]))
    table = {}
    for method in methods:
        for budget in sorted({row["budget"] for row in record["rows"] if row["method"] == method}):
            picked = [row for row in record["rows"] if row["method"] == method and row["budget"] == budget]
            table[method, budget] = {
                metric: [row[metric]["median"] for row in picked if row[metric] is not None]
                for metric in ("spearman", "mae", "near_termination_prior")}
            table[method, budget]["wall_s"] = [row.get("wall_s") for row in picked if row.get("wall_s") is not None]

    lines = [f"# Prior quality against meta-training budget ({DOMAIN})", "",
             f"Produced by `{record['command']}`.", "",
             f"Each cell: the median over seeds {record['seeds']} of each seed's median over its first "
             f"{record['n_tasks']} meta-test maps (in brackets: the lowest and highest seed). Budgets are env steps of one run "
             f"of {max(record['budgets'])} steps (the prior saved as the run passed them). Meta block: "
             f"`{json.dumps(record['meta'])}`. `{RANDOM}`: a randomly initialised MD3QN of the same architecture. "
             "V near goal: the prior's mean value on the cells next to the goal, where V* = 1.", "",
             "| method | env steps | meta-updates | Spearman | MAE | V near goal | wall time (s) |", "|---|---|---|---|---|---|---|"]
    updates = {(row["method"], row["budget"]): row.get("updates") for row in record["rows"]}
    for (method, budget), cells in table.items():
        def cell(values: list[float], digits: int = 2) -> str:
            if not values:
                return "-"
            text = f"{np.median(values):.{digits}f}"
            return text if len(values) == 1 else f"{text} [{min(values):.{digits}f}, {max(values):.{digits}f}]"
        lines.append(f"| {method} | {budget} | {updates[method, budget] or '-'} | {cell(cells['spearman'])} | "
                     f"{cell(cells['mae'])} | {cell(cells['near_termination_prior'])} | {cell(cells['wall_s'], 0)} |")
    (folder / "README.md").write_text("\n".join(lines) + "\n")

    figure, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for axis, metric, label in zip(axes, ("spearman", "mae"), ("Spearman(V_theta, V*)", "MAE(V_theta, V*)")):
        for method in methods:
            if method == RANDOM:
                values = table[method, 0][metric]
                axis.axhline(float(np.median(values)), color="black", linestyle="--", label=RANDOM)
                continue
            budgets = [b for (m, b) in table if m == method]
            medians = [np.median(table[method, b][metric]) for b in budgets]
            low = [min(table[method, b][metric]) for b in budgets]
            high = [max(table[method, b][metric]) for b in budgets]
            axis.plot(budgets, medians, marker="o", label=method)
            axis.fill_between(budgets, low, high, alpha=0.2)
        axis.set_xscale("log")
        axis.set_xticks(record["budgets"], [f"{b // 1000}k" if b % 1000 == 0 else str(b) for b in record["budgets"]])
        axis.minorticks_off()
        axis.set_xlabel("meta-training env steps")
        axis.set_ylabel(label)
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(folder / "prior_budget.png", dpi=120)
    plt.close(figure)


if __name__ == "__main__":
    main()
