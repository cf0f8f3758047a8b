"""Result files of a sweep: one JSON file per job, written atomically, validated on load, and the counts check.

A result records what the job was (its id and the key of its inputs), the config, seed, package version, wall time
and the counts it actually used (env interactions and updates), and, for a meta-test job, the learning curve. A
file that cannot be read, lacks a field, or was produced from other inputs raises :class:`ResultFileError` naming
it: results are never silently mixed.

A meta-train result is a record of its artifacts (``artifacts``: file name -> SHA-256 of the bytes; ``weights``: file
name -> :func:`weights_digest`). The record stays valid when the artifacts are gone (a fresh clone holds the records
only, :mod:`~sb3_metashape.experiments.runner`); an artifact that is there but changed is refused.
"""

from __future__ import annotations

import hashlib
import json
import math
import zipfile
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from sb3_metashape.common.files import atomic_write_text

__all__ = ["CURVE_FIELDS", "RESULT_FORMAT", "CountsMismatchError", "ResultFileError", "artifacts_present", "check_counts",
           "file_digest", "read_result", "same_weights", "weights_digest", "write_result"]

RESULT_FORMAT = "sb3_metashape.result/2"
_FIELDS = {"format": str, "job": str, "kind": str, "key": str, "domain": str, "method": str, "seed": int,
           "config": dict, "package_version": str, "wall_time_s": float, "env_steps": int, "updates": int}
#: a meta-test result's curve: the fields every curve has, then those only some have (discrete actions)
_CURVE_FIELDS = ("gradient_steps", "returns", "env_steps_at")
CURVE_FIELDS = (*_CURVE_FIELDS, "top_action_share")


class ResultFileError(ValueError):
    """A result file that is corrupt, incomplete, or was produced by a different job or configuration."""


class CountsMismatchError(RuntimeError):
    """Methods that should have used the same env interactions and updates did not."""


def write_result(path: Path, result: dict[str, Any]) -> None:
    """Write ``result`` to ``path`` atomically (a crash leaves no half-written file).

    :param path: the result file
    :param result: a JSON-serialisable result record
    """
    atomic_write_text(path, json.dumps(result, indent=1, sort_keys=True) + "\n")


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def weights_digest(path: Path) -> str:
    """SHA-256 of what an artifact holds rather than of its bytes: of an SB3 zip, its ``.pth`` members (the
    parameters and optimizer states; the zip's timestamps and its ``data`` member differ between two saves of the same
    model), in name order; of any other file, its bytes (``torch.save`` of the same tensors gives the same bytes)."""
    if path.suffix != ".zip" or not zipfile.is_zipfile(path):
        return file_digest(path)
    digest = hashlib.sha256()
    with zipfile.ZipFile(path) as archive:
        for name in sorted(n for n in archive.namelist() if n.endswith(".pth")):
            digest.update(name.encode() + b"\0" + hashlib.sha256(archive.read(name)).digest())
    return digest.hexdigest()


def same_weights(weights: dict[str, str] | None, other: dict[str, str] | None) -> bool:
    """Whether two meta-train records' ``weights`` name the same trained model: the same :func:`weights_digest` of
    each SB3 model zip. A prior file is computed from the model, and its bytes change with the prior file format, so
    it does not count.

    :param weights: one record's ``weights`` (``None``: none recorded)
    :param other: the other record's
    :return: whether the models are the same
    """
    if weights is None or other is None:
        return False
    return ({name: digest for name, digest in weights.items() if name.endswith(".zip")}
            == {name: digest for name, digest in other.items() if name.endswith(".zip")})


def artifacts_present(path: Path, result: dict[str, Any]) -> bool:
    """Whether every artifact of the result at ``path`` is next to it (:func:`read_result` has refused changed ones)."""
    return all((path.parent / name).is_file() for name in result.get("artifacts", {}))


def read_result(path: Path, job_id: str, key: str, checkpoints: int | None = None) -> dict[str, Any]:
    """Read and validate the result file of job ``job_id``.

    :param path: the result file
    :param job_id: the job it must belong to
    :param key: the key of the job's inputs it must have been produced with
    :param checkpoints: for a meta-test result, the number of curve points it must hold
    :raises ResultFileError: unreadable JSON, a missing or mistyped field, another job or other inputs, a curve of
        the wrong length or with non-finite returns, an artifact (``artifacts``: file name -> SHA-256, next to the
        result file) that is there but changed (a missing one is allowed: :func:`artifacts_present`)
    """
    try:
        result = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResultFileError(f"{path}: unreadable result file ({exc}); delete it to run the job again") from exc
    if not isinstance(result, dict):
        raise ResultFileError(f"{path}: not a result record; delete it to run the job again")
    for name, kind in _FIELDS.items():
        value = result.get(name)
        ok = isinstance(value, (int, float)) if kind is float else isinstance(value, kind)
        if not ok or isinstance(value, bool):
            raise ResultFileError(f"{path}: field {name!r} is missing or not a {kind.__name__}; delete the file "
                                  "to run the job again")
    if result["format"] != RESULT_FORMAT or result["job"] != job_id:
        raise ResultFileError(f"{path}: holds {result['format']!r} of job {result['job']!r}, expected job {job_id!r}")
    if result["key"] != key:
        raise ResultFileError(
            f"{path}: was produced with other inputs (key {result['key']} != {key}): the config, split or its "
            "meta-training changed since. Use another --out, or delete the stale results to run them again"
        )
    if result["env_steps"] < 0 or result["updates"] < 0:
        raise ResultFileError(f"{path}: negative counts")
    if checkpoints is not None:
        _check_curve(path, result, checkpoints)
    for name, digest in result.get("artifacts", {}).items():
        artifact = path.parent / name
        if artifact.is_file() and file_digest(artifact) != digest:
            raise ResultFileError(
                f"{path}: its artifact {artifact} changed since the job wrote it (another run's, or another "
                f"machine's); move the artifacts of {path.parent} aside to run the job again and compare its weights "
                f"with this record, or delete {path} too to run it as new")
    return result


def _check_curve(path: Path, result: dict[str, Any], checkpoints: int) -> None:
    curve = result.get("curve")
    if not isinstance(curve, dict) or any(not isinstance(curve.get(name), list) for name in _CURVE_FIELDS):
        raise ResultFileError(f"{path}: no learning curve ({', '.join(_CURVE_FIELDS)})")
    for name in (n for n in CURVE_FIELDS if n in curve):
        if not isinstance(curve[name], list):
            raise ResultFileError(f"{path}: curve {name!r} is not a list")
        if len(curve[name]) != checkpoints:
            raise ResultFileError(f"{path}: curve {name!r} has {len(curve[name])} points, expected {checkpoints} "
                                  "(the run stopped before its last checkpoint)")
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in curve["returns"]):
        raise ResultFileError(f"{path}: non-finite returns in the curve")


def check_counts(results: Iterable[dict[str, Any]], what: str, group: tuple[str, ...]) -> None:
    """Fail unless all results of each group used the same env interactions and updates.

    :param results: result records
    :param what: what the results are, for the message (``"meta-training"``, ``"meta-testing"``)
    :param group: the fields whose values form a group (e.g. ``("seed",)``, ``("seed", "task_index")``)
    :raises CountsMismatchError: a group whose methods differ, with every method's counts and job
    """
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
    for result in results:
        groups[tuple(result.get(name) for name in group)].append(result)
    problems = []
    for values, members in sorted(groups.items(), key=lambda item: str(item[0])):
        counts = {(r["env_steps"], r["updates"]) for r in members}
        if len(counts) > 1:
            where = ", ".join(f"{name}={value}" for name, value in zip(group, values))
            listing = "; ".join(f"{r['method']}: {r['env_steps']} env steps, {r['updates']} updates ({r['job']})"
                                for r in sorted(members, key=lambda r: r["method"]))
            problems.append(f"{where}: {listing}")
    if problems:
        raise CountsMismatchError(
            f"{what}: methods used different env interactions or updates, so the comparison is not fair:\n  "
            + "\n  ".join(problems)
        )
