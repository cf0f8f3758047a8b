"""Shape a stock SB3 DQN with the shipped maze prior on 8x8 grid mazes that the prior never trained on.

    python examples/shaping_mazes.py                  # the README's main command: 8 unseen maps
    python examples/shaping_mazes.py --maps 16 --workers 4
    python examples/shaping_mazes.py --meta-train     # first re-create the prior with MetaDQN (Algorithm 1)

With ``--meta-train`` the script meta-trains the prior itself, as the sweep job that made the shipped one did (the
same settings, seed and maps; 500k env steps unless ``--meta-timesteps`` says otherwise), and shapes with that.

The shipped prior ``mazes-ours`` (``sb3_metashape.priors``) is the V head of OURS' seed-0 meta-training in the
paper-budget maze sweep. The maps are the held-out maps of that split (its record's ``split``): maps it never trained
on. On each map, SB3's DQN (``MlpPolicy`` on the flattened frame) learns three times, each with the settings that the
paper sweep tuned for it (``paper.test.shaping_agents`` of the packaged mazes.yaml) and the same env-step budget:
without shaping, shaped by the prior (``PotentialShapingWrapper(env, prior)``), and shaped by the true ``V*``, the
limit. Every ``--eval-freq`` env steps the greedy policy plays ``--eval-episodes`` episodes from random starts of the
unshaped map. The script prints, per map and over all maps, the success AUC (the mean success rate over that curve),
the final success rate and whether the map is solved (every final episode reaches the goal), and writes
``results.json`` and ``learning_curves.png`` under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecTransposeImage

from sb3_metashape import MetaDQN, PotentialShapingWrapper, Prior, priors
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.experiments.config import load_config
from sb3_metashape.experiments.methods import method_agent_kwargs, method_meta_settings
from sb3_metashape.shaping import OraclePotential
from sb3_metashape.tasks import GridMazes

#: each variant's label and the sweep method whose tuned settings its DQN takes
VARIANTS = {"DQN": "no_shaping", "DQN + prior": "ours", "DQN + V* (limit)": "oracle"}
SHIPPED = "mazes-ours"  # OURS at the paper's budget (docs/prior.md#shipped-priors)


def train_dqn(task_index: int, method: str, prior: str | Prior, args: argparse.Namespace) -> np.ndarray:
    """Stock DQN on unseen map ``task_index`` as the sweep's ``method`` runs it (no shaping, the prior or ``V*``):
    its success curve, the greedy policy's success rate at each evaluation."""
    set_torch_threads(1)
    config = load_config("mazes", "paper")
    mazes = GridMazes(**config["distribution"])
    task = mazes.task(task_index)
    potential = {"no_shaping": None, "ours": prior, "oracle": OraclePotential(task)}[method]
    env = task.make_env() if potential is None else PotentialShapingWrapper(task.make_env(), potential, mazes.gamma)
    folder = args.out / "evaluations" / f"task{task_index}_{method}"
    eval_env = VecTransposeImage(DummyVecEnv([lambda: Monitor(task.make_env())]))  # as SB3 wraps the training env
    evaluation = EvalCallback(eval_env, eval_freq=args.eval_freq, n_eval_episodes=args.eval_episodes,
                              log_path=str(folder), verbose=0)
    evaluation.eval_env.seed(args.seed + 1000)  # the same evaluation episodes for every variant
    agent = {**config["test"]["agent"], **method_agent_kwargs(config, method, "shaping")}
    DQN("MlpPolicy", env, gamma=mazes.gamma, seed=args.seed, device="cpu", **agent).learn(
        args.test_timesteps, callback=evaluation)
    return np.load(folder / "evaluations.npz")["results"].mean(axis=1)  # return 1 at the goal: the success rate


def meta_train(train: list, split_seed: int, args: argparse.Namespace) -> Path:
    """Re-create the shipped prior's meta-training with MetaDQN on its training maps, with the sweep's settings and
    its seed (that of the split); the prior file's path."""
    config = load_config("mazes", "paper")
    settings = {k: v for k, v in method_meta_settings(config, "ours").items() if k != "total_timesteps"}
    start = time.perf_counter()
    meta = MetaDQN("CnnPolicy", train, seed=split_seed, verbose=0, **settings)
    meta.learn(args.meta_timesteps or config["meta"]["total_timesteps"], progress_bar=True)
    path = args.out / "prior.pt"
    meta.save_prior(path)
    print(f"meta-trained on {len(train)} maps in {time.perf_counter() - start:.0f} s: {meta.meta_iterations} "
          f"meta-iterations; prior saved to {path}")
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--maps", type=int, default=8, help="unseen maps, the first of the prior's held-out maps")
    protocol = load_config("mazes", "paper")["test"]
    env_steps_per_update = protocol["agent"]["train_freq"]  # SB3's DQN: one gradient step per train_freq env steps
    parser.add_argument("--test-timesteps", type=int, default=protocol["total_gradient_steps"] * env_steps_per_update,
                        help="env steps of each DQN run (default: the paper sweep's horizon, 20k)")
    parser.add_argument("--eval-freq", type=int, default=protocol["eval_interval"] * env_steps_per_update,
                        help="env steps between evaluations (default: the paper sweep's interval, 2000)")
    parser.add_argument("--eval-episodes", type=int, default=protocol["n_eval_episodes"],
                        help="greedy episodes per evaluation (default: the paper sweep's, 3)")
    parser.add_argument("--meta-train", action="store_true",
                        help="meta-train the prior from scratch (the shipped prior's command) instead of loading it")
    parser.add_argument("--meta-timesteps", type=int, default=None,
                        help="env steps of --meta-train (default: the shipped prior's, the paper's 500k)")
    parser.add_argument("--workers", type=int, default=2, help="DQN runs side by side")
    parser.add_argument("--seed", type=int, default=0, help="seed of each DQN run (the split is the shipped prior's)")
    parser.add_argument("--out", type=Path, default=Path("runs/mazes_example"))
    args = parser.parse_args()
    set_torch_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)

    split = priors.record(SHIPPED)["split"]  # maps are drawn one after another: the first held-out maps are the same
    mazes = GridMazes(**load_config("mazes", "paper")["distribution"])
    train, test = mazes.split(split["n_train"], max(args.maps, split["n_test"]), seed=split["seed"])
    test = test[:args.maps]
    prior = meta_train(train, split["seed"], args) if args.meta_train else priors.load(SHIPPED)

    runs = [(task.index, method, prior) for task in test for method in VARIANTS.values()]
    with ProcessPoolExecutor(args.workers) as pool:
        curves = list(pool.map(train_dqn, *zip(*runs), [args] * len(runs)))
    curves = np.array(curves).reshape(len(test), len(VARIANTS), -1)  # map, variant, evaluation
    auc, final = curves.mean(axis=2), curves[:, :, -1]
    solved = final >= 1.0

    columns = [f"{v}: AUC / final" for v in VARIANTS]
    print("\n" + f"{'unseen map':<20}" + "".join(f"{c:>{len(c) + 3}}" for c in columns))
    for k, task in enumerate(test):
        print(f"{task.task_id:<20}" + "".join(f"{f'{a:.2f} / {f:.2f}':>{len(c) + 3}}"
                                             for c, a, f in zip(columns, auc[k], final[k])))
    for name, values in (("mean", (auc.mean(axis=0), final.mean(axis=0))), ("std", (auc.std(axis=0), final.std(axis=0)))):
        print(f"{name:<20}" + "".join(f"{f'{a:.2f} / {f:.2f}':>{len(c) + 3}}" for c, a, f in zip(columns, *values)))
    print(f"{'maps solved':<20}" + "".join(f"{f'{n} of {len(test)}':>{len(c) + 3}}"
                                          for c, n in zip(columns, solved.sum(axis=0))))

    steps = (np.arange(curves.shape[2]) + 1) * args.eval_freq
    plot_curves(steps, curves, args.out / "learning_curves.png")
    rows = [{"task": task.task_id, "index": task.index,
             **{variant: {"curve": curves[k, v].tolist(), "auc": float(auc[k, v]), "final": float(final[k, v]),
                          "solved": bool(solved[k, v])} for v, variant in enumerate(VARIANTS)}}
            for k, task in enumerate(test)]
    summary = {variant: {"auc_mean": float(auc[:, v].mean()), "auc_std": float(auc[:, v].std()),
                         "final_mean": float(final[:, v].mean()), "final_std": float(final[:, v].std()),
                         "solved": int(solved[:, v].sum())} for v, variant in enumerate(VARIANTS)}
    (args.out / "results.json").write_text(json.dumps(
        {"args": {k: str(v) for k, v in vars(args).items()}, "prior": "meta-trained" if args.meta_train else SHIPPED,
         "eval_steps": steps.tolist(), "maps": rows, "summary": summary}, indent=2))
    print(f"\ncurves: {args.out / 'learning_curves.png'}; numbers: {args.out / 'results.json'}")


def plot_curves(steps: np.ndarray, curves: np.ndarray, path: Path) -> None:
    """Mean success rate over maps of each variant, with the spread (std) over maps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(5, 3.5))
    for v, variant in enumerate(VARIANTS):
        mean, std = curves[:, v].mean(axis=0), curves[:, v].std(axis=0)
        axis.plot(steps, mean, label=variant, linestyle="--" if "limit" in variant else "-")
        axis.fill_between(steps, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), alpha=0.15)
    axis.set_xlabel("env steps")
    axis.set_ylabel("greedy success rate (unshaped)")
    axis.set_title(f"8x8 mazes, {curves.shape[0]} unseen maps: mean ± std")
    axis.set_ylim(-0.02, 1.02)
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


if __name__ == "__main__":
    main()
