"""Which class saved an SB3 zip: the ``algorithm`` attribute that this package's algorithms record in it."""

from __future__ import annotations

import json
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import TypeVar

__all__ = ["saved_algorithm", "subclasses"]

T = TypeVar("T")


def subclasses(cls: type) -> list[type]:
    """Every subclass of ``cls``, direct or not."""
    return [sub for direct in cls.__subclasses__() for sub in (direct, *subclasses(direct))]


def saved_algorithm(path: str | Path, classes: Sequence[type[T]], hint: str = "") -> type[T]:
    """The class among ``classes`` that saved the zip at ``path`` (by the ``algorithm`` attribute in its data).

    :param path: a zip written by ``save`` (``.zip`` may be left out, as with SB3's ``load``)
    :param classes: the classes the zip may hold
    :param hint: what to say after the error's first part, e.g. what the caller starts from
    :raises ValueError: not an SB3 zip, or the zip of a class not in ``classes``
    """
    path = Path(path)
    if not path.exists() and path.with_suffix(".zip").exists():
        path = path.with_suffix(".zip")
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path} is not a saved Stable-Baselines3 model: {exc}") from exc
    name = data.get("algorithm") if isinstance(data, dict) else None
    by_name = {cls.__name__: cls for cls in classes}
    if name not in by_name:
        raise ValueError(f"{path} is not a saved {' or '.join(sorted(by_name))}" + (f": {hint}" if hint else ""))
    return by_name[name]
