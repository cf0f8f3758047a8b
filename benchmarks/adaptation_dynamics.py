"""Why Algorithm 2 trails VANILLA MAML from the same theta: what its heads do during meta-testing, and which
candidate cause, changed alone, closes the gap.

    python benchmarks/adaptation_dynamics.py --meta runs/small/cartpoles-meta --seeds 0-2 --tasks-per-seed 2 \\
        --out runs/adaptation_dynamics --report docs/results/adaptation_dynamics

Every variant meta-tests from the same meta-trained theta (OURS' ``model.zip`` of each seed under ``--meta``: the
runner's ``--meta-out`` folder of a CartPoles sweep at ``--scale``) on the seed's first ``--tasks-per-seed``
meta-test tasks, exactly as the runner does (:func:`~sb3_metashape.experiments.evaluation.meta_test`: the config's
agent, horizon and evaluation; every Algorithm 2 variant with OURS' tuned ``test.method_agents.ours``,
``vanilla_maml`` with its own). Every ``eval_interval`` gradient steps it also records, on the task's reference states
(:func:`~sb3_metashape.experiments.prior_quality.cartpole_reference_values`, Monte-Carlo returns of a controller):
the mean of ``V(s)`` and of ``max_a A(s, a)``, and the MAE and Spearman of ``V`` against the reference.

The variants (each changes one thing of Algorithm 2 as :class:`~sb3_metashape.AdaptiveShapingDQN` implements it):

- ``alg2``: Algorithm 2 (eq. 10, then eq. 11 on the updated network, one Adam, the online V shapes eq. 10);
- ``vanilla_maml``: plain double Q-learning on ``Q`` from theta (the VANILLA MAML baseline);
- ``no_value_update``: eq. 10 only; ``V`` moves only through the shared trunk;
- ``target_value_shaping``: eq. 10 shaped by the target network's ``V`` (held between target updates);
- ``two_optimizers``: eq. 10 and eq. 11 each with its own Adam state;
- ``value_head_only``: eq. 11 moves the V head only, not the trunk that the A head shares
  (``AdaptiveShapingDQN(value_update="value_head")``);
- ``target_network_y``: eq. 11's target ``y`` from the target network instead of the online one.

One job is (variant, seed, task); a finished job (``<variant>/seed<s>_task<k>.json``) is not run again. With
``--report DIR``: ``DIR/README.md`` (the table) and ``DIR/adaptation_dynamics.png`` (return and mean ``V`` over
gradient steps).
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_metashape import AdaptiveShapingDQN
from sb3_metashape.common.files import atomic_write_text
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.experiments.cli import parse_seeds
from sb3_metashape.experiments.config import load_config
from sb3_metashape.experiments.domains import get_domain
from sb3_metashape.experiments.evaluation import meta_test
from sb3_metashape.experiments.methods import (MODEL_FILE, Adaptation, Method, meta_test_agent_kwargs,
                                              method_agent_kwargs)
from sb3_metashape.experiments.prior_quality import ReferenceValues, meta_test_tasks, reference_values, task_quality
from sb3_metashape.experiments.stats import quartiles
from sb3_metashape.meta_test.vanilla_maml import VanillaMAMLDQN

DOMAIN = "cartpoles"


class TargetValueShaping(AdaptiveShapingDQN):
    """Eq. 10 shaped by the target network's V head (updated every ``target_update_interval`` steps)."""

    def shaping_potentials(self, samples: ReplayBufferSamples, value: th.Tensor,
                           next_value: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        with th.no_grad():
            return self.q_net_target.value(samples.observations), self.q_net_target.value(samples.next_observations)


class NoValueUpdate(AdaptiveShapingDQN):
    """Eq. 10 only: the V head is not trained (it moves only through the trunk)."""

    def adaptation_step(self, samples: ReplayBufferSamples) -> tuple[float, float]:
        a_loss = self.advantage_loss(samples)
        self._gradient_step(a_loss)
        with th.no_grad():
            return a_loss.item(), self.value_loss(samples).item()


class TwoOptimizers(AdaptiveShapingDQN):
    """Eq. 10 and eq. 11 each with its own Adam moments (the paper's two updates "with stepsize alpha")."""

    def _setup_model(self) -> None:
        super()._setup_model()
        self.value_optimizer = th.optim.Adam(self.policy.parameters(), lr=self.learning_rate)

    def adaptation_step(self, samples: ReplayBufferSamples) -> tuple[float, float]:
        a_loss = self.advantage_loss(samples)
        self._gradient_step(a_loss)
        optimizer, self.policy.optimizer = self.policy.optimizer, self.value_optimizer
        try:
            v_loss = self.value_loss(samples)
            self._gradient_step(v_loss)
        finally:
            self.policy.optimizer = optimizer
        return a_loss.item(), v_loss.item()


class TargetNetworkY(AdaptiveShapingDQN):
    """Eq. 11 toward ``y = max_a A(s, a) + V(s)`` of the target network, as DQN targets are."""

    def value_loss(self, samples: ReplayBufferSamples) -> th.Tensor:
        with th.no_grad():
            value, advantage = self.q_net_target.value_and_advantage(samples.observations)
            y = advantage.max(dim=-1).values + value
        return F.mse_loss(self.q_net.value(samples.observations), y)


#: each variant's class and its arguments
VARIANTS: dict[str, tuple[type, dict[str, Any]]] = {
    "alg2": (AdaptiveShapingDQN, {}), "vanilla_maml": (VanillaMAMLDQN, {}), "no_value_update": (NoValueUpdate, {}),
    "target_value_shaping": (TargetValueShaping, {}), "two_optimizers": (TwoOptimizers, {}),
    "value_head_only": (AdaptiveShapingDQN, {"value_update": "value_head"}), "target_network_y": (TargetNetworkY, {}),
}


def own_settings(config: dict[str, Any], variant: str) -> dict[str, Any]:
    """The variant's own meta-test agent settings: VANILLA MAML's ``test.method_agents.vanilla_maml``, and OURS'
    ``test.method_agents.ours`` for Algorithm 2 and each of its one-change variants, so that ``alg2`` and
    ``vanilla_maml`` meta-test as the runner's OURS and VANILLA MAML do."""
    return method_agent_kwargs(config, "vanilla_maml" if variant == "vanilla_maml" else "ours")


def probed(cls: type, reference: ReferenceValues, every: int) -> type:
    """``cls`` recording :func:`probe` on ``reference`` after each ``every``-th gradient step, and before the first
    (on theta: ``from_meta`` loads it after the model is built)."""

    class Probed(cls):  # type: ignore[misc, valid-type]
        def _setup_model(self) -> None:
            super()._setup_model()
            self.probes: list[dict[str, Any]] = []

        def train(self, gradient_steps: int, batch_size: int = 100) -> None:
            before = self._n_updates
            if not self.probes:
                self.probes.append(probe(self, reference))
            super().train(gradient_steps, batch_size)
            if self._n_updates // every > before // every:
                self.probes.append(probe(self, reference))

    Probed.__name__ = cls.__name__
    return Probed


def probe(model: AdaptiveShapingDQN | VanillaMAMLDQN, reference: ReferenceValues) -> dict[str, Any]:
    """The network's heads on the reference states: mean V, mean max_a A, and V against the reference values."""
    with th.no_grad():
        value, advantage = model.q_net.value_and_advantage(th.as_tensor(reference.observations, dtype=th.float32))
    quality = task_quality(lambda observations: model.q_net.value(th.as_tensor(observations, dtype=th.float32))
                           .detach().numpy(), reference)
    return {"gradient_steps": int(model._n_updates), "mean_value": float(value.mean()),
            "mean_max_advantage": float(advantage.max(dim=-1).values.mean()), "mae": quality["mae"],
            "spearman": quality["spearman"], "near_termination_value": quality["near_termination_prior"]}


def run_job(variant: str, seed: int, task_index: int, scale: str, meta: str, out: str) -> dict[str, Any]:
    """Meta-test one variant on one task from the seed's OURS theta; the runner's curve with the probes."""
    set_torch_threads(1)
    config = load_config(DOMAIN, scale)
    ctx = get_domain(DOMAIN).context(config, seed)
    [reference] = reference_values([ctx.distribution.task(task_index)], DOMAIN)
    variant_class, variant_kwargs = VARIANTS[variant]
    cls = probed(variant_class, reference, config["test"]["eval_interval"])
    agents = []

    def adapt(ctx_: Any, folder: Path | None, env: Any, own: dict[str, Any]) -> Any:
        agents.append(cls.from_meta(Path(meta) / f"seed{seed}" / "meta" / "ours" / MODEL_FILE, env, **variant_kwargs,
                                    **{**meta_test_agent_kwargs(ctx_), **own_settings(ctx_.config, variant)}))
        return agents[-1]

    result = meta_test(Method(variant, None, None, Adaptation(cls, adapt), ("adaptation",)), ctx, "adaptation",
                       task_index, None)
    record = {"variant": variant, "seed": seed, "task_index": task_index, **result, "probes": agents[0].probes}
    path = Path(out) / variant / f"seed{seed}_task{task_index}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(record))
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meta", required=True, help="the runner's --meta-out folder of a CartPoles sweep")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--seeds", default="0-2")
    parser.add_argument("--tasks-per-seed", type=int, default=2)
    parser.add_argument("--scale", default="small")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("runs/adaptation_dynamics"))
    parser.add_argument("--report", type=Path, default=None, help="write README.md and the figure here")
    args = parser.parse_args()
    jobs = [(variant, seed, task.index) for seed in parse_seeds(args.seeds)
            for task in meta_test_tasks(DOMAIN, args.scale, seed, args.tasks_per_seed)
            for variant in args.variants]
    todo = [job for job in jobs if not (args.out / job[0] / f"seed{job[1]}_task{job[2]}.json").exists()]
    print(f"{len(jobs)} jobs, {len(jobs) - len(todo)} done", flush=True)
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [pool.submit(run_job, *job, args.scale, args.meta, str(args.out)) for job in todo]
        for future in futures:
            record = future.result()
            print(f"{record['variant']} seed {record['seed']} task {record['task_index']}: final return "
                  f"{record['returns'][-1]:.1f}, mean V {record['probes'][-1]['mean_value']:.1f}", flush=True)
    records = [json.loads((args.out / v / f"seed{s}_task{k}.json").read_text()) for v, s, k in jobs]
    if args.report is not None:
        write_report(records, args, args.report)


def summarize(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per variant: median [IQR] over jobs of the AUC, the final return and the probes at the end."""
    rows = []
    for variant in dict.fromkeys(r["variant"] for r in records):
        own = [r for r in records if r["variant"] == variant]
        last = [r["probes"][-1] for r in own]
        rows.append({"variant": variant, "jobs": len(own),
                     "auc": quartiles([float(np.mean(r["returns"])) for r in own]),
                     "final": quartiles([r["returns"][-1] for r in own]),
                     "peak_value": quartiles([max(p["mean_value"] for p in r["probes"]) for r in own]),
                     **{key: quartiles([p[key] for p in last if p[key] is not None])
                        for key in ("mean_value", "mean_max_advantage", "mae", "spearman")}})
    return rows


def write_report(records: list[dict[str, Any]], args: argparse.Namespace, folder: Path) -> None:
    """``README.md`` with the table and ``adaptation_dynamics.png`` with the median curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def cell(q: dict[str, Any]) -> str:
        return f"{q['median']:.1f} [{q['q25']:.1f}, {q['q75']:.1f}]"

    folder.mkdir(parents=True, exist_ok=True)
    command = (f"python benchmarks/adaptation_dynamics.py --meta {args.meta} --variants {' '.join(args.variants)} "
               f"--seeds {args.seeds} --tasks-per-seed {args.tasks_per_seed} --scale {args.scale} "
               f"--out {args.out} --report {folder}")
    lines = ["# Algorithm 2 against VANILLA MAML: the heads during meta-testing", "", "```bash", command, "```", "",
             "Median [IQR] over (seed, task) jobs. AUC and final: the runner's greedy return on the unshaped task. "
             "At the end of the run, on the task's reference states (Monte-Carlo returns of the reference "
             "controller): mean V, mean max_a A, MAE and Spearman of V against the reference; peak V: the largest "
             "mean V of the run.", "",
             "| variant | jobs | AUC | final return | mean V | peak mean V | mean max_a A | MAE of V | Spearman of V |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in summarize(records):
        lines.append(f"| {row['variant']} | {row['jobs']} | {cell(row['auc'])} | {cell(row['final'])} | "
                     f"{cell(row['mean_value'])} | {cell(row['peak_value'])} | {cell(row['mean_max_advantage'])} | "
                     f"{cell(row['mae'])} | {cell(row['spearman'])} |")
    atomic_write_text(folder / "README.md", "\n".join(lines) + "\n")
    figure, (returns, values) = plt.subplots(1, 2, figsize=(10, 3.8))
    for variant in dict.fromkeys(r["variant"] for r in records):
        own = [r for r in records if r["variant"] == variant]
        returns.plot(own[0]["gradient_steps"], np.median([r["returns"] for r in own], axis=0), label=variant)
        steps = [p["gradient_steps"] for p in own[0]["probes"]]
        values.plot(steps, np.median([[p["mean_value"] for p in r["probes"]] for r in own], axis=0), label=variant)
    returns.set(xlabel="gradient steps", ylabel="greedy return (median over jobs)")
    values.set(xlabel="gradient steps", ylabel="mean V on reference states (median)")
    returns.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(folder / "adaptation_dynamics.png", dpi=100)


if __name__ == "__main__":
    main()
