"""The paper's figures as PNG files, drawn from ``summary.json`` (and, for Figure 2, the prior-quality record of the
meta-learned prior).

- Figure 2: the meta-learned ``V_theta`` beside the true ``V*`` on an unseen maze, with the Spearman correlation
  over all test mazes;
- Figure 3: per domain and case, the learning curves (median and interquartile band; with ``stats.solved_return``,
  on CoinRun and MiniGrid: mean and std of the solve ratio) of every method;
- Figure 4a: hand-designed shaping (Manhattan, Euclidean) against OURS, NO SHAPING and the ORACLE ``Phi = V*`` on
  mazes;
- Figure 4b: DDPG on continuous CartPoles;
- Figure 4c: OURS, PEARL, MQL, OURS + PEARL and OURS + MQL (adaptation case), on any domain whose sweep ran them
  (the paper's is CoinRun).

The ORACLE curve (``Phi = V*``) is drawn wherever the domain has it (mazes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sb3_metashape.experiments.methods import SCALED_ORACLES  # noqa: E402
from sb3_metashape.experiments.report import LIMITS, method_label  # noqa: E402
from sb3_metashape.tasks import GridMazes, Task  # noqa: E402

__all__ = ["FIGURE2_FILE", "FIGURE4A_METHODS", "FIGURE4C_METHODS", "ORACLE_SCALE_METHODS", "learning_curves", "value_map",
           "domain_figures"]

#: Figure 2's file under a sweep's ``figures/``
FIGURE2_FILE = "figure2_mazes_value_map.png"
FIGURE4A_METHODS = ("ours", "manhattan", "euclidean", "no_shaping", "oracle")
FIGURE4C_METHODS = ("ours", "pearl", "mql", "ours_pearl", "ours_mql")
#: the figure of what a potential's scale costs: ``Phi = c V*`` beside OURS and NO SHAPING (not in the paper)
ORACLE_SCALE_METHODS = ("ours", "no_shaping", "oracle", *SCALED_ORACLES)
_COLORS = {"ours": "tab:red", "no_shaping": "tab:gray", "naive_averaging": "tab:blue",
           "rainbow_naive_averaging": "tab:cyan", "mddqn": "tab:green", "vanilla_maml": "tab:purple",
           "manhattan": "tab:orange", "euclidean": "tab:brown", "random_noise": "tab:pink",
           "random_network": "tab:olive", "oracle": "black", "policy_maml": "gold", "norml": "navy",
           "lirpg_meta": "lime", "pearl": "teal", "ours_pearl": "darkred",
           "mql": "magenta", "ours_mql": "indigo",
           **dict(zip(SCALED_ORACLES, ("silver", "darkgray", "dimgray")))}


def learning_curves(summary: dict[str, Any], path: Path, title: str, methods: tuple[str, ...] | None = None) -> Path:
    """Learning curves of ``methods`` (all: ``None``) on the original return against gradient steps.

    :param summary: the sweep's summary (:func:`~sb3_metashape.experiments.stats.summarize`)
    :param path: the PNG to write
    :param title: the figure's title
    :param methods: which methods to draw, in this order (those not in the summary are skipped)
    """
    x = np.asarray(summary["gradient_steps"])
    names = [n for n in (methods or summary["methods"]) if n in summary["methods"]]
    solve_ratio = summary["aggregation"] == "solve_ratio"
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name in names:
        entry = summary["methods"][name]
        if solve_ratio:
            centre, spread = (np.asarray(entry["solve_ratio"][k]) for k in ("mean", "std"))
            low, high = centre - spread, centre + spread
        else:
            centre, low, high = (np.asarray(entry["curve"][k]) for k in ("median", "q25", "q75"))
        style = {"color": _COLORS.get(name), "linestyle": "--" if name in LIMITS else "-"}
        ax.plot(x, centre, label=method_label(name), linewidth=2 if name == "ours" else 1.3, **style)
        ax.fill_between(x, low, high, color=style["color"], alpha=0.15, linewidth=0)
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("solve ratio (mean ± std over runs)" if solve_ratio else "return (median, IQR)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _save(fig, path)


def _save(fig: Any, path: Path) -> Path:
    """Write ``fig`` to ``path`` (a PNG; folders created) and close it."""
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def value_map(values: list[list[float | None]], task: Task, correlation: dict[str, Any], path: Path) -> Path:
    """Figure 2: ``V_theta`` at every free cell of an unseen maze (left) beside the true ``V*`` (right).

    :param values: the meta-learned potential at every cell of ``task`` (``None`` at walls:
        :func:`~sb3_metashape.experiments.prior_quality.value_grid`)
    :param task: the maze (a GridMazes task not seen in meta-training)
    :param correlation: Spearman statistics over all test mazes (``median``, ``mean``, ``n_maps``:
        :func:`~sb3_metashape.experiments.stats.value_map_statistics`)
    :param path: the PNG to write
    """
    learned = np.array(values, dtype=np.float64)  # None -> nan
    true = np.where(task.params["walls"], np.nan, GridMazes.optimal_values(task))
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 4.0))
    for ax, values, label in ((axes[0], learned, "meta-learned $V_\\theta$"), (axes[1], true, "true $V^*$")):
        image = ax.imshow(np.ma.masked_invalid(values), cmap="viridis")
        ax.imshow(np.where(task.params["walls"], 1.0, np.nan), cmap="Greys", vmin=0, vmax=1.2)
        for (r, c), mark in ((task.params["start"], "S"), (task.params["goal"], "G")):
            ax.text(c, r, mark, ha="center", va="center", color="white", fontweight="bold")
        ax.set_title(label)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(image, ax=ax, fraction=0.046)
    fig.suptitle(f"{task.task_id}: Spearman(V_theta, V*) median {correlation['median']:.2f}, "
                 f"mean {correlation['mean']:.2f} over {correlation['n_maps']} test mazes", fontsize=9)
    return _save(fig, path)


def domain_figures(summary: dict[str, Any], domain: str, case: str, folder: Path) -> list[Path]:
    """The figures of a domain and case: Figure 3, with Figure 4a for mazes (shaping) and Figure 4c for the
    adaptation case when the sweep ran a context method (PEARL or MQL, alone or with OURS); Figure 4b for continuous
    CartPoles (the paper's Figure 3 has no continuous column). The scaled oracles (``Phi = c V*``) get a figure of
    their own, beside ORACLE, OURS and NO SHAPING, and stay out of Figure 3.

    :param summary: the sweep's summary
    :param domain: domain name
    :param case: meta-test case
    :param folder: where the PNGs go
    """
    if domain == "cartpoles-continuous":
        return [learning_curves(summary, folder / "figure4b_cartpoles_continuous_ddpg.png",
                                "continuous CartPoles: DDPG, shaping only")]
    paths = [learning_curves(summary, folder / f"figure3_{domain}_{case}.png", f"{domain}, {case}",
                             tuple(name for name in summary["methods"] if name not in SCALED_ORACLES))]
    if domain == "mazes" and case == "shaping":
        paths.append(learning_curves(summary, folder / "figure4a_mazes_hand_designed.png",
                                     "mazes: hand-designed shaping vs OURS", FIGURE4A_METHODS))
    if set(SCALED_ORACLES) & set(summary["methods"]):
        paths.append(learning_curves(summary, folder / f"oracle_scale_{domain}.png",
                                     f"{domain}: Phi = c V* at several scales c", ORACLE_SCALE_METHODS))
    if case == "adaptation" and set(FIGURE4C_METHODS[1:]) & set(summary["methods"]):
        paths.append(learning_curves(summary, folder / f"figure4c_{domain}_context.png",
                                     f"{domain}: context meta-RL with and without OURS", FIGURE4C_METHODS))
    return paths
