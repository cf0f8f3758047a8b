"""``TUNING.md`` and ``tuning_curves.png``: a tuning record (``tuning.json``, written by
:func:`~sb3_metashape.experiments.tuning.tune`) as its ranked table of candidates, the chosen settings as YAML to copy
into the config, and every candidate's mean curve."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from sb3_metashape.experiments.methods import get_method
from sb3_metashape.experiments.report import method_label, seeds_text

__all__ = ["TUNING_FILE", "TABLE_FILE", "FIGURE_FILE", "render_tuning", "tuning_curves", "settings_label", "show_value"]

#: the tuning record, the table and the figure under a tuning's output folder
TUNING_FILE = "tuning.json"
TABLE_FILE = "TUNING.md"
FIGURE_FILE = "tuning_curves.png"


def show_value(value: Any) -> str:
    """A setting's value as YAML and the command line write it (lists and mappings as JSON)."""
    return json.dumps(value) if isinstance(value, (list, dict)) else str(value)


def settings_label(overrides: dict[str, Any]) -> str:
    """A candidate's settings on one line: ``key=value, ...``."""
    return ", ".join(f"{key}={show_value(value)}" for key, value in overrides.items())


def render_tuning(record: dict[str, Any]) -> str:
    """``TUNING.md``: the ranked table of ``record`` (``tuning.json``), the chosen settings and the horizon."""
    chosen = record["candidates"][0]
    horizon = record["horizon"]
    settings_key = record.get("settings_key", "test.agent")
    tuned = settings_key != "test.agent"
    if record["case"] == "adaptation":
        origin = ", from each seed's meta-trained model"
    else:  # the stock agent, shaped by the method's potential (from each seed's meta-training where it has one)
        trained = get_method(record["method"]).artifact_key is not None
        origin = ", with the potential of each seed's meta-training" if trained else ""
    who = (f"{record['agent'][0].upper()}{record['agent'][1:]}{origin}, on tasks held out from meta-training and "
           "meta-testing (neither the seed's meta-training tasks nor any seed's meta-test task)"
           if tuned else f"NO SHAPING ({record['agent']} on the raw task) on meta-training tasks only")
    lines = [
        f"# Tuning the meta-test agent: {record['domain']} ({record['scale']})"
        + (f", the settings of {method_label(record['method'])} ({record['case']} case)" if tuned else ""), "",
        f"Produced by `{record['command']}` (sb3-metashape {record['package_version']}; "
        f"{record['wall_time_s']:.0f} s of job time, summed over jobs).", "",
        f"{who}: seeds "
        f"{seeds_text(record['seeds'])}, tasks {', '.join(f'{s}: {list(t)}' for s, t in record['tasks'].items())} "
        f"(seed: task indices). Horizon: {horizon['total_gradient_steps']} gradient steps, evaluated every "
        f"{horizon['eval_interval']} on {horizon['n_eval_episodes']} episodes. Every candidate is "
        f"`{settings_key}` with the values in its row"
        + (f" (a `meta.` value: of `{record['meta_key']}`, over `meta`; each such candidate meta-trains the method "
           "once per seed)" if record.get("meta_key") else "")
        + ". Ranked by the mean AUC over tasks (the average original return over the horizon, the sweep's metric), "
        "ties by the mean final return. \"80% at\" is the first "
        "gradient step at which the candidate's median curve (over tasks) has risen 80% of the way from its first to "
        "its final value (-: it ends no higher than it starts).", "",
        "| rank | settings | AUC mean | AUC median | final mean | final median | 80% at | env steps | job time (s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in record["candidates"]:
        mark = " **(chosen)**" if c is chosen else ""
        lines.append(f"| {c['rank']} | {settings_label(c['overrides'])}{mark} | {c['auc']['mean']:.2f} | "
                     f"{c['auc']['median']:.2f} | {c['final_return']['mean']:.2f} | {c['final_return']['median']:.2f} "
                     f"| {c['reaches_80pct_at'] if c['reaches_80pct_at'] is not None else '-'} | {c['env_steps']} | "
                     f"{c['wall_time_s']:.0f} |")
    step, (first, final) = chosen["reaches_80pct_at"], (chosen["curve"]["median"][0], chosen["curve"]["median"][-1])
    if step is None:
        course = f"goes from {first:.2f} to {final:.2f}: it ends no higher than it starts"
    else:
        course = f"rises from {first:.2f} to {final:.2f}; it is 80% of the way at gradient step {step}"
    lines += [
        "", "## Chosen", "",
        f"Candidate `{chosen['id']}`: {settings_label(chosen['overrides'])}. Its median curve {course}. As "
        f"`{settings_key}`:", "",
        "```yaml", *(f"{key}: {show_value(value)}" for key, value in chosen["agent"].items()), "```", "",
        *([f"and as `{record['meta_key']}` (its own meta-training settings over `meta`):", "", "```yaml",
           *(f"{key}: {show_value(value)}" for key, value in chosen["meta"].items()), "```", ""]
          if record.get("meta_key") else []),
        f"Curves: [{FIGURE_FILE}]({FIGURE_FILE}); every candidate's per-task numbers: [{TUNING_FILE}]({TUNING_FILE}).",
        "",
    ]
    return "\n".join(lines)


def tuning_curves(record: dict[str, Any], path: Path) -> Path:
    """``tuning_curves.png``: each candidate's mean curve over the tuning tasks, the chosen one in black."""
    import matplotlib.pyplot as plt

    from sb3_metashape.experiments.figures import _save

    fig, ax = plt.subplots(figsize=(13.0, 5.0))
    colors = plt.get_cmap("tab20").colors
    for c in reversed(record["candidates"]):  # the chosen one drawn last, on top
        chosen = c["rank"] == 1
        ax.plot(c["curve"]["gradient_steps"], c["curve"]["mean"], linewidth=2.6 if chosen else 1.0,
                color="black" if chosen else colors[(c["rank"] - 2) % len(colors)], alpha=1.0 if chosen else 0.8,
                label=f"{c['rank']}. {settings_label(c['overrides'])}{' (chosen)' if chosen else ''}")
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("return (mean over tuning tasks)")
    who = record["method"] if record.get("settings_key", "test.agent") != "test.agent" else "NO SHAPING"
    ax.set_title(f"{record['domain']} ({record['scale']}, {record['case']}): {who}, tuning candidates by rank")
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    ax.legend(handles[::-1], labels[::-1], fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, path)
