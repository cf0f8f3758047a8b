"""Priors shipped with the package: meta-trained at the paper's budget, loaded by name.

.. code-block:: python

    import gymnasium as gym
    from sb3_metashape import PotentialShapingWrapper, priors

    priors.names()                        # ['cartpoles-ours']
    env = PotentialShapingWrapper(gym.make("CartPole-v1", max_episode_steps=200), priors.load("cartpoles-ours"))

Each prior ``<name>.pt`` has a record ``<name>.json`` beside it: the command and package version that made it, the
sweep's split (``split.seed``: the meta-test tasks of that seed are tasks it never trained on), the file's SHA-256, and
its prior quality on those tasks. The files go through :meth:`Prior.load <sb3_metashape.Prior.load>`'s validation,
and :func:`load` also checks the file against its record's checksum.
"""

from __future__ import annotations

import hashlib
import json
from importlib import resources
from typing import Any

import torch as th

from sb3_metashape.shaping.prior import Prior, PriorFileError

__all__ = ["names", "record", "load"]


#: the folder of the shipped files (inside the installed package)
_FILES = resources.files(__name__)


def names() -> list[str]:
    """The names of the shipped priors, sorted."""
    return sorted(entry.name[:-len(".json")] for entry in _FILES.iterdir() if entry.name.endswith(".json"))


def record(name: str) -> dict[str, Any]:
    """The record of the shipped prior ``name``: ``description``, ``domain``, ``method``, ``scale``, ``command``,
    ``package_version``, ``meta_train_record``, ``split``, ``sha256``, ``bytes`` and ``quality``.

    :param name: one of :func:`names`
    :raises ValueError: an unknown name (the error lists the known ones)
    """
    known = names()
    if name not in known:
        raise ValueError(f"no shipped prior called {name!r}; the shipped priors are {known}")
    return json.loads(_FILES.joinpath(f"{name}.json").read_text(encoding="utf-8"))


def load(name: str, device: th.device | str = "cpu") -> Prior:
    """Load the shipped prior ``name``, checked against its record's checksum and by :meth:`Prior.load`.

    :param name: one of :func:`names`
    :param device: torch device for evaluation
    :raises ValueError: an unknown name
    :raises PriorFileError: a file that does not match its record, or that :meth:`Prior.load` refuses
    """
    expected = record(name)["sha256"]
    with resources.as_file(_FILES.joinpath(f"{name}.pt")) as path:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        if digest != expected:
            raise PriorFileError(f"shipped prior {name!r}: {path} has SHA-256 {digest}, its record says {expected}; "
                                 "reinstall the package")
        return Prior.load(path, device=device)
