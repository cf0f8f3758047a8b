"""Why the README example's CartPoles prior gives stock DQN a head start and then holds it back: the candidate
causes, each changed alone, and what the shaped agent's greedy policy does.

    python benchmarks/cartpoles_shaping_ablation.py --seeds 0 --n-tasks 5 --workers 2 \\
        --out runs/cartpoles_shaping_ablation --report docs/results/cartpoles_shaping_ablation

The setting is ``examples/meta_train_cartpoles.py``'s: per seed, MetaDQN on 100 CartPoles tasks (the ``small``
distribution, 200-step episodes) with the example's settings, then stock SB3 DQN (the tuned ``test.agent`` of the
``small`` config, MLP 32-32) for 20k env steps on the seed's first ``--n-tasks`` unseen tasks, greedy return (3
episodes) every 2000 env steps. Each variant changes one thing of that setting (:data:`VARIANTS`); the two
``no_shaping`` rows are the references. At every evaluation, on the task's reference states
(:func:`~sb3_metashape.experiments.prior_quality.cartpole_reference_values`) the script also records the greedy
policy's ``one_action_share`` (the share of states where it takes its most frequent action: 1 = one action
everywhere), ``myopic_share`` (the share where it takes the action whose next state has the higher potential
``gamma Phi(s')``, ``Phi = 0`` at a termination), ``controller_agreement`` (the share where it takes the reference
controller's action) and ``mean_max_q``. Per (seed, meta variant) the prior is scored once: the action-dependent part
of the shaped reward, ``|gamma Phi(s'_right) - gamma Phi(s'_left)|`` on the reference states (the raw reward is 1),
and the prior's MAE and value one step before termination against the reference.

Priors are cached under ``--out/priors``, runs under ``--out/runs`` (a finished run is not repeated). With
``--report DIR``: ``DIR/README.md`` and ``DIR/cartpoles_shaping_ablation.png``.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_metashape import MetaDQN, PotentialShapingWrapper, Prior
from sb3_metashape.common.files import atomic_write_text
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.experiments.cli import parse_seeds
from sb3_metashape.experiments.config import load_config
from sb3_metashape.experiments.prior_quality import ReferenceValues, controller_actions, reference_values, task_quality
from sb3_metashape.experiments.stats import quartiles
from sb3_metashape.shaping import ScaledPotential
from sb3_metashape.tasks import CartPoles
from sb3_metashape.tasks.cartpoles import CartPolesVecEnv

DOMAIN = "cartpoles"
META_SETTINGS = dict(meta_batch_size=10, steps_per_task=50, gradient_steps=10, learning_rate=1e-3)  # the example's
N_TRAIN, TEST_STEPS, EVAL_EVERY, EVAL_EPISODES = 100, 20_000, 2_000, 3


@dataclass(frozen=True)
class MetaVariant:
    """How the prior is meta-trained: env steps and the inner step size alpha."""

    timesteps: int = 50_000
    inner_learning_rate: float = 0.01


@dataclass(frozen=True)
class Variant:
    """One row: the prior (``None``: no shaping), a scale on it, and the stock DQN's changes to ``test.agent``."""

    meta: MetaVariant | None = MetaVariant()
    potential_scale: float = 1.0
    agent: dict[str, Any] = field(default_factory=dict)


VARIANTS: dict[str, Variant] = {
    "no_shaping": Variant(meta=None),
    "no_shaping_n_steps_3": Variant(meta=None, agent={"n_steps": 3}),
    "prior": Variant(),
    "prior_n_steps_3": Variant(agent={"n_steps": 3}),
    "prior_half_scale": Variant(potential_scale=0.5),
    "prior_target_update_250": Variant(agent={"target_update_interval": 250}),
    "prior_net_256_256": Variant(agent={"policy_kwargs": {"net_arch": [256, 256]}}),
    "prior_meta_200k": Variant(meta=MetaVariant(timesteps=200_000)),
    "prior_alpha_0.1": Variant(meta=MetaVariant(inner_learning_rate=0.1)),
    "prior_alpha_0.001": Variant(meta=MetaVariant(inner_learning_rate=0.001)),
}


def distribution() -> CartPoles:
    return CartPoles(**load_config(DOMAIN, "small")["distribution"])


def prior_path(out: Path, meta: MetaVariant, seed: int) -> Path:
    return out / "priors" / f"steps{meta.timesteps}_alpha{meta.inner_learning_rate}_seed{seed}.pt"


def meta_train(meta: MetaVariant, seed: int, out: Path) -> Path:
    """The prior of ``meta`` on seed ``seed``'s 100 meta-training tasks (cached)."""
    path = prior_path(out, meta, seed)
    if not path.exists():
        set_torch_threads(1)
        train, _ = distribution().split(n_train=N_TRAIN, n_test=1, seed=seed)
        model = MetaDQN("MlpPolicy", train, seed=seed, inner_learning_rate=meta.inner_learning_rate, **META_SETTINGS)
        model.learn(meta.timesteps)
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save_prior(path)
    return path


def next_potentials(potential: Any, states: np.ndarray, pole_length: float) -> np.ndarray:
    """``gamma Phi(s'_a)`` for a = 0, 1 from each state (0 where the step terminates), shape ``(n, 2)``."""
    columns = []
    for action in (0, 1):
        env = CartPolesVecEnv([pole_length] * len(states), monitor=False)
        env.reset()
        env.state = np.asarray(states, dtype=np.float64).copy()
        observations, _, terminated, _ = env.step(np.full(len(states), action))
        columns.append(np.where(terminated, 0.0, potential.gamma * potential(observations.astype(np.float32))))
    return np.stack(columns, axis=1)


class PolicyProbe(BaseCallback):
    """Every ``every`` env steps: the greedy return on the raw task and the greedy policy on the reference states."""

    def __init__(self, eval_env: Any, reference: ReferenceValues, potential_next: np.ndarray | None,
                 every: int) -> None:
        super().__init__()
        self.eval_env, self.reference, self.potential_next, self.every = eval_env, reference, potential_next, every
        self.records: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0:
            self.records.append(self.probe())
        return True

    def probe(self) -> dict[str, Any]:
        mean, _ = evaluate_policy(self.model, self.eval_env, n_eval_episodes=EVAL_EPISODES, deterministic=True,
                                  warn=False)
        with th.no_grad():
            q = self.model.q_net(th.as_tensor(self.reference.observations, dtype=th.float32)).numpy()
        greedy = q.argmax(axis=1)
        record = {"env_steps": int(self.num_timesteps), "return": float(mean), "mean_max_q": float(q.max(1).mean()),
                  "one_action_share": float(max(greedy.mean(), 1 - greedy.mean())),
                  "controller_agreement": float((greedy == controller_actions(self.reference.observations)).mean())}
        if self.potential_next is not None:
            record["myopic_share"] = float((greedy == self.potential_next.argmax(axis=1)).mean())
        return record


def run(variant_name: str, seed: int, task_index: int, out: str) -> dict[str, Any]:
    """One stock-DQN run of a variant on a task; its probes."""
    set_torch_threads(1)
    variant, out_path = VARIANTS[variant_name], Path(out)
    config = load_config(DOMAIN, "small")
    task = distribution().task(task_index)
    [reference] = reference_values([task], DOMAIN)
    env, potential_next = task.make_env(), None
    if variant.meta is not None:
        potential = ScaledPotential(Prior.load(meta_train(variant.meta, seed, out_path)), variant.potential_scale)
        env = PotentialShapingWrapper(env, potential, potential.gamma)
        potential_next = next_potentials(potential, reference.observations, task.params["pole_length"])
    eval_env = DummyVecEnv([lambda: Monitor(task.make_env())])
    eval_env.seed(seed + 1000)  # as the example's EvalCallback: the same evaluation episodes for every variant
    agent = {**config["test"]["agent"], "policy_kwargs": {"net_arch": [32, 32]}, **variant.agent}
    probe = PolicyProbe(eval_env, reference, potential_next, EVAL_EVERY)
    DQN("MlpPolicy", env, seed=seed, device="cpu", **agent).learn(TEST_STEPS, callback=probe)
    record = {"variant": variant_name, "seed": seed, "task_index": task_index, "probes": probe.records}
    path = out_path / "runs" / variant_name / f"seed{seed}_task{task_index}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(record))
    return record


def prior_statistics(meta: MetaVariant, seed: int, tasks: list, out: Path) -> dict[str, Any]:
    """The prior's shaping terms and quality on the tasks' reference states, median over tasks."""
    prior = Prior.load(meta_train(meta, seed, out))
    rows = []
    for task, reference in zip(tasks, reference_values(tasks, DOMAIN)):
        nxt = next_potentials(prior, reference.observations, task.params["pole_length"])
        quality = task_quality(prior, reference)
        rows.append({"action_term": float(np.abs(nxt[:, 1] - nxt[:, 0]).mean()), "mae": quality["mae"],
                     "spearman": quality["spearman"], "near_end": quality["near_termination_prior"],
                     "mean_phi": float(prior(reference.observations).mean()),
                     "mean_reference": float(reference.values.mean())})
    return {key: float(np.median([row[key] for row in rows])) for key in rows[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--n-tasks", type=int, default=5, help="unseen tasks per seed (the example's split)")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("runs/cartpoles_shaping_ablation"))
    parser.add_argument("--report", type=Path, default=None, help="write README.md and the figure here")
    args = parser.parse_args()
    seeds = parse_seeds(args.seeds)
    tests = {seed: list(distribution().split(n_train=N_TRAIN, n_test=args.n_tasks, seed=seed)[1]) for seed in seeds}
    metas = list(dict.fromkeys(VARIANTS[v].meta for v in args.variants if VARIANTS[v].meta is not None))
    with ProcessPoolExecutor(args.workers) as pool:  # priors first, so that runs do not train one twice
        list(pool.map(meta_train, *zip(*[(meta, seed, args.out) for meta in metas for seed in seeds])))
        jobs = [(v, seed, task.index) for seed in seeds for task in tests[seed] for v in args.variants]
        todo = [job for job in jobs if not (args.out / "runs" / job[0] / f"seed{job[1]}_task{job[2]}.json").exists()]
        print(f"{len(jobs)} runs, {len(jobs) - len(todo)} done", flush=True)
        for record in pool.map(run, *zip(*[(*job, str(args.out)) for job in todo])) if todo else []:
            print(f"{record['variant']} seed {record['seed']} task {record['task_index']}: returns "
                  f"{[round(p['return']) for p in record['probes']]}", flush=True)
    records = [json.loads((args.out / "runs" / v / f"seed{s}_task{k}.json").read_text()) for v, s, k in jobs]
    priors = {(meta, seed): prior_statistics(meta, seed, tests[seed], args.out) for meta in metas for seed in seeds}
    if args.report is not None:
        write_report(records, priors, args, args.report)


def write_report(records: list[dict[str, Any]], priors: dict[tuple, dict[str, Any]], args: argparse.Namespace,
                 folder: Path) -> None:
    """``README.md`` (the runs' table and the priors' table) and the figure of median greedy returns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def cell(values: list[float]) -> str:
        q = quartiles(values)
        return f"{q['median']:.2f} [{q['q25']:.2f}, {q['q75']:.2f}]" if max(values) <= 1 else \
            f"{q['median']:.1f} [{q['q25']:.1f}, {q['q75']:.1f}]"

    folder.mkdir(parents=True, exist_ok=True)
    command = (f"python benchmarks/cartpoles_shaping_ablation.py --variants {' '.join(args.variants)} --seeds "
               f"{args.seeds} --n-tasks {args.n_tasks} --out {args.out} --report {folder}")
    lines = ["# Stock DQN shaped by the example's CartPoles prior: what changes the slowdown", "", "```bash",
             command, "```", "",
             "Median [IQR] over runs (seed x task). AUC: the mean greedy return over the evaluations; final: the "
             "last one. At the last evaluation, on the task's reference states: `one action`: the share of states "
             "where the greedy policy takes its most frequent action; `myopic`: the share where it takes the action "
             "with the higher `gamma Phi(s')`; `controller`: the share where it agrees with the reference "
             "controller; `max Q`: the mean of max_a Q.", "",
             "| variant | runs | AUC | final return | one action | myopic | controller | max Q |",
             "|---|---|---|---|---|---|---|---|"]
    variants = list(dict.fromkeys(r["variant"] for r in records))
    for variant in variants:
        own = [r for r in records if r["variant"] == variant]
        last = [r["probes"][-1] for r in own]
        myopic = cell([p["myopic_share"] for p in last]) if "myopic_share" in last[0] else "-"
        lines.append(f"| {variant} | {len(own)} | {cell([np.mean([p['return'] for p in r['probes']]) for r in own])}"
                     f" | {cell([p['return'] for p in last])} | {cell([p['one_action_share'] for p in last])} | "
                     f"{myopic} | {cell([p['controller_agreement'] for p in last])} | "
                     f"{cell([p['mean_max_q'] for p in last])} |")
    lines += ["", "The priors on the same reference states (median over the seed's test tasks): `action term`: the "
              "mean of `|gamma Phi(s'_right) - gamma Phi(s'_left)|`, the part of the shaped reward that depends on the "
              "action (the raw reward is 1 for either); `near end`: the prior one step before termination (the "
              "reference is 1).", "",
              "| meta-training | seed | action term | mean Phi | mean reference | MAE | Spearman | near end |",
              "|---|---|---|---|---|---|---|---|"]
    for (meta, seed), row in priors.items():
        lines.append(f"| {meta.timesteps} env steps, alpha {meta.inner_learning_rate} | {seed} | "
                     f"{row['action_term']:.2f} | {row['mean_phi']:.1f} | {row['mean_reference']:.1f} | "
                     f"{row['mae']:.1f} | {row['spearman']:.2f} | {row['near_end']:.1f} |")
    atomic_write_text(folder / "README.md", "\n".join(lines) + "\n")
    figure, axis = plt.subplots(figsize=(7, 4))
    for variant in variants:
        own = [r for r in records if r["variant"] == variant]
        steps = [p["env_steps"] for p in own[0]["probes"]]
        axis.plot(steps, np.median([[p["return"] for p in r["probes"]] for r in own], axis=0), label=variant,
                  linestyle="--" if variant.startswith("no_shaping") else "-")
    axis.set(xlabel="env steps", ylabel="greedy return (median over runs)")
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(folder / "cartpoles_shaping_ablation.png", dpi=100)


if __name__ == "__main__":
    main()
