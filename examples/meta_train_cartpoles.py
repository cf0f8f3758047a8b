"""Meta-train a shaping prior on CartPoles, save it, and train stock SB3 DQN on unseen tasks with and without it,
and with the prior shipped in the package (``sb3_metashape.priors``, meta-trained at the paper's budget).

    python examples/meta_train_cartpoles.py                  # the small default (about 4 min on 2 cores)
    python examples/meta_train_cartpoles.py --meta-timesteps 200000 --n-test-tasks 8 --workers 4

The tasks are the shipped prior's split (its record's ``split``): the script meta-trains its own prior on the same
training tasks, on a far smaller budget, and tests both priors on held-out tasks that neither trained on. DQN uses the
tuned settings of the `small` CartPoles sweep (``test.agent`` of the packaged cartpoles.yaml, chosen by
``sb3-metashape tune``: docs/results/tuning/cartpoles/TUNING.md) and its horizon, the same for every variant. Every
``--eval-freq`` env steps the greedy policy plays ``--eval-episodes`` episodes of the unshaped task; the script prints
each run's AUC (the mean of that curve) and final return, their mean and spread over the unseen tasks, and writes
``prior.pt``, ``meta_dqn.zip``, ``results.json`` and ``learning_curves.png`` under ``--out``.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.monitor import Monitor

from sb3_metashape import MetaDQN, PotentialShapingWrapper, Prior, priors
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.experiments.config import load_config
from sb3_metashape.tasks import CartPoles

VARIANTS = ("DQN", "DQN + prior", "DQN + shipped prior")
SHIPPED = "cartpoles-ours"  # OURS at the paper's budget (docs/prior.md#shipped-priors)


def train_dqn(task_index: int, variant: int, prior: str | Prior | None, args: argparse.Namespace) -> np.ndarray:
    """Stock DQN on unseen task ``task_index`` (shaped by the prior, a file or a ``Prior``, if given): its learning
    curve, the mean original return of the greedy policy at each evaluation."""
    set_torch_threads(1)
    config = load_config("cartpoles", "small")
    task = CartPoles(**config["distribution"]).task(task_index)
    env = task.make_env() if prior is None else PotentialShapingWrapper(task.make_env(), prior)
    folder = args.out / "evaluations" / f"task{task_index}_variant{variant}"
    evaluation = EvalCallback(Monitor(task.make_env()), eval_freq=args.eval_freq, n_eval_episodes=args.eval_episodes,
                              log_path=str(folder), verbose=0)
    evaluation.eval_env.seed(args.seed + 1000)  # the same evaluation episodes with and without the prior
    agent = {**config["test"]["agent"], "policy_kwargs": {"net_arch": [32, 32]}}
    DQN("MlpPolicy", env, seed=args.seed, device="cpu", **agent).learn(args.test_timesteps, callback=evaluation)
    return np.load(folder / "evaluations.npz")["results"].mean(axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meta-timesteps", type=int, default=50_000, help="env steps of meta-training")
    parser.add_argument("--test-timesteps", type=int, default=20_000,
                        help="env steps of each DQN run (the small sweep's 5000 gradient steps x 4)")
    parser.add_argument("--n-test-tasks", type=int, default=5)
    parser.add_argument("--eval-freq", type=int, default=2_000, help="env steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2, help="DQN runs side by side")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the meta-training and of each DQN run (the split is the shipped prior's)")
    parser.add_argument("--out", type=Path, default=Path("runs/cartpoles_example"))
    args = parser.parse_args()
    set_torch_threads(1)

    distribution = CartPoles(**load_config("cartpoles", "small")["distribution"])  # 200-step episodes
    split = priors.record(SHIPPED)["split"]  # tasks are drawn one after another: the first test tasks are the same
    train, test = distribution.split(split["n_train"], args.n_test_tasks, seed=split["seed"])
    meta = MetaDQN("MlpPolicy", train, seed=args.seed, verbose=0, meta_batch_size=10, steps_per_task=50,
                   gradient_steps=10, learning_rate=1e-3, inner_learning_rate=0.01)
    meta.learn(args.meta_timesteps, progress_bar=True)
    args.out.mkdir(parents=True, exist_ok=True)
    meta.save(args.out / "meta_dqn.zip")
    meta.save_prior(args.out / "prior.pt")
    print(f"meta-trained on {len(train)} CartPoles tasks: {meta.meta_iterations} meta-iterations, "
          f"prior saved to {args.out / 'prior.pt'}")

    shaping = (None, str(args.out / "prior.pt"), priors.load(SHIPPED))  # one per variant
    runs = [(task.index, v, prior) for task in test for v, prior in enumerate(shaping)]
    with ProcessPoolExecutor(args.workers) as pool:
        curves = list(pool.map(train_dqn, *zip(*runs), [args] * len(runs)))
    curves = np.array(curves).reshape(len(test), len(VARIANTS), -1)  # task, variant, evaluation
    auc, final = curves.mean(axis=2), curves[:, :, -1]

    columns = [f"{v} AUC / final" for v in VARIANTS]
    print("\n" + f"{'unseen task':<22}{'pole length':>12}" + "".join(f"{c:>{len(c) + 4}}" for c in columns))
    table = [(task.task_id, f"{task.params['pole_length']:.2f}", auc[k], final[k]) for k, task in enumerate(test)]
    table += [("mean", "", auc.mean(axis=0), final.mean(axis=0)), ("std", "", auc.std(axis=0), final.std(axis=0))]
    for name, length, aucs, finals in table:
        print(f"{name:<22}{length:>12}" + "".join(f"{f'{a:.1f} / {f:.1f}':>{len(c) + 4}}"
                                                  for c, a, f in zip(columns, aucs, finals)))
    steps = (np.arange(curves.shape[2]) + 1) * args.eval_freq
    plot_curves(steps, curves, args.out / "learning_curves.png")
    rows = [{"task": task.task_id, "pole_length": task.params["pole_length"],
             **{variant: {"curve": curves[k, v].tolist(), "auc": float(auc[k, v]), "final": float(final[k, v])}
                for v, variant in enumerate(VARIANTS)}} for k, task in enumerate(test)]
    (args.out / "results.json").write_text(json.dumps(
        {"args": {k: str(v) for k, v in vars(args).items()}, "eval_steps": steps.tolist(), "tasks": rows,
         "mean": {variant: {"auc": float(auc[:, v].mean()), "final": float(final[:, v].mean())}
                  for v, variant in enumerate(VARIANTS)}}, indent=2))
    print(f"\ncurves: {args.out / 'learning_curves.png'}; numbers: {args.out / 'results.json'}")


def plot_curves(steps: np.ndarray, curves: np.ndarray, path: Path) -> None:
    """Median and interquartile band over tasks of each variant's learning curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(5, 3.5))
    for v, variant in enumerate(VARIANTS):
        q25, median, q75 = np.percentile(curves[:, v], [25, 50, 75], axis=0)
        axis.plot(steps, median, label=variant)
        axis.fill_between(steps, q25, q75, alpha=0.2)
    axis.set_xlabel("env steps")
    axis.set_ylabel("greedy return (unshaped)")
    axis.set_title(f"CartPoles, {curves.shape[0]} unseen tasks: median and IQR")
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


if __name__ == "__main__":
    main()
