"""Hyper-parameters of the experiments: one versioned YAML file per domain (as rl-zoo3 does), one block per scale.

A file holds a ``defaults`` block and one block per scale (``smoke``, ``small``, ``paper``); a scale's block is
merged into the defaults key by key (nested mappings are merged, everything else replaced). The sections of a
resolved config are:

- ``distribution``: keyword arguments of the domain's task sampler;
- ``split``: ``n_train`` and ``n_test``, the meta-train / meta-test split drawn at the start of each seed;
- ``meta``: :class:`~sb3_metashape.meta_dqn.multitask_dqn.MultiTaskDQN` keyword arguments and ``total_timesteps``;
- ``rainbow``: extra keyword arguments of RAINBOW + NAIVE AVERAGING's agent;
- ``test``: meta-testing: ``agent`` (keyword arguments of every meta-test agent: the domain's stock SB3 agent,
  DQN or DDPG, and the adaptation agents), ``total_gradient_steps``, ``eval_interval``, ``n_eval_episodes``, and
  optionally ``shaping_network`` (``{policy, policy_kwargs}`` of the shaping case's stock agent, when it is not the
  meta-trained network's architecture), ``shaping_agents`` and ``method_agents`` (``{method: {argument: value}}``:
  a method's own settings over ``test.agent`` in the shaping and the adaptation case, chosen by per-method tuning);
- ``random_noise_scale``: standard deviation of RANDOM NOISE SHAPING;
- ``stats``: ``bootstrap_reps`` and, for CoinRun, ``solved_return`` (a level counts as solved at this return);
- ``tune``: the grid searches that choose ``test.agent`` and ``test.method_agents``
  (:mod:`~sb3_metashape.experiments.tuning`);
- ``gates``: the reference comparisons a sweep must pass before it ranks methods, per case
  (:func:`~sb3_metashape.experiments.gates.evaluate_gates`);
- ``comparisons``: pairs of methods whose P(better > than) the report gives beside P(OURS > method), per case, such
  as the paper's claims of Figure 4c and C5 (:func:`~sb3_metashape.experiments.gates.evaluate_comparisons`).
"""

from __future__ import annotations

import copy
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

__all__ = ["AGENT_SETTINGS", "ConfigError", "SCALES", "config_path", "load_config", "merge"]

SCALES = ("smoke", "small", "paper")
#: how a sweep sets its meta-test agents: each method with its own settings of the case over ``test.agent``
#: (``test.shaping_agents``, ``test.method_agents``), or one setting for all (``test.agent`` only)
AGENT_SETTINGS = ("per-method", "shared")
#: ``method_meta``: each meta-trained method's own meta-training settings over ``meta`` (``{method: {key: value}}``)
SECTIONS = frozenset({"distribution", "split", "meta", "method_meta", "rainbow", "policy_maml", "pearl", "mql", "test",
                      "random_noise_scale", "stats", "tune", "gates", "comparisons"})
REQUIRED = {
    "split": ("n_train", "n_test"),
    "meta": ("total_timesteps", "meta_batch_size", "steps_per_task", "gradient_steps", "batch_size", "buffer_size"),
    "test": ("agent", "total_gradient_steps", "eval_interval", "n_eval_episodes"),
    "stats": ("bootstrap_reps",),
}
#: optional keys of ``test``: the shaping case's stock network (``{policy, policy_kwargs}``), and each method's own
#: agent settings (``{method: {argument: value}}``) in the shaping case (over ``test.agent``) and the adaptation case
OPTIONAL_TEST_KEYS = ("shaping_network", "shaping_agents", "method_agents")


class ConfigError(ValueError):
    """A config file that is missing, unreadable or incomplete."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a mapping that repeats a key (plain YAML keeps the last one silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        keys = [self.construct_object(key, deep=deep) for key, _ in node.value]
        repeated = sorted({str(key) for key in keys if keys.count(key) > 1})
        if repeated:
            raise yaml.constructor.ConstructorError(None, None, f"repeated keys {repeated}", node.start_mark)
        return super().construct_mapping(node, deep=deep)


def config_path(domain: str) -> Path:
    """The packaged config file of ``domain`` (``sb3_metashape/experiments/configs/<domain>.yaml``)."""
    return Path(str(resources.files("sb3_metashape.experiments") / "configs" / f"{domain}.yaml"))


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``override``: nested mappings are merged key by key, other values replaced.

    :param base: the defaults (not modified)
    :param override: the values that win (not modified)
    """
    merged = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def load_config(domain: str, scale: str, path: str | Path | None = None) -> dict[str, Any]:
    """The resolved config of ``domain`` at ``scale``.

    :param domain: domain name (selects the packaged file unless ``path`` is given)
    :param scale: ``smoke``, ``small`` or ``paper``
    :param path: a config file to read instead of the packaged one
    :raises ConfigError: unknown scale, unreadable file, unknown section, unknown key of ``test`` or missing key
    """
    if scale not in SCALES:
        raise ConfigError(f"unknown scale {scale!r}; choose from {list(SCALES)}")
    path = Path(path) if path is not None else config_path(domain)
    try:
        document = yaml.load(path.read_text(), Loader=_UniqueKeyLoader)  # noqa: S506 - a safe loader
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot read the config file {path}: {exc}") from exc
    if not isinstance(document, dict) or scale not in document:
        raise ConfigError(f"{path} has no {scale!r} block")
    config = merge(document.get("defaults") or {}, document[scale] or {})
    unknown = set(config) - SECTIONS
    if unknown:
        raise ConfigError(f"{path} ({scale}): unknown sections {sorted(unknown)}; allowed: {sorted(SECTIONS)}")
    for section, keys in REQUIRED.items():
        missing = [key for key in keys if key not in config.get(section, {})]
        if missing:
            raise ConfigError(f"{path} ({scale}): {section} lacks {missing}")
    allowed = {*REQUIRED["test"], *OPTIONAL_TEST_KEYS}
    unknown = set(config["test"]) - allowed
    if unknown:  # e.g. a file from before test.ddpg_agent became test.agent: its settings would be silently dropped
        raise ConfigError(f"{path} ({scale}): unknown keys {sorted(unknown)} in test; allowed: "
                          f"{sorted(allowed)} (every meta-test agent's arguments, DDPG's too, go in test.agent)")
    return config
