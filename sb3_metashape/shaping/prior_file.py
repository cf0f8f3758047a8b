"""The prior file: how :meth:`Prior.save <sb3_metashape.shaping.prior.Prior.save>` writes a prior's fields and how
:meth:`Prior.load <sb3_metashape.shaping.prior.Prior.load>` reads them back, refusing anything that is not one.

Format 2: one ASCII header line ``sb3_metashape.Prior 2 sha256=<hex digest of the body>\\n`` followed by the body, a
``torch.save`` archive of data only: for each of ``features_extractor`` and ``value_head`` its architecture as data
(:mod:`sb3_metashape.shaping.architecture`) and its state dict, the observation space as data, ``gamma``,
``normalize_images``, ``transpose_images`` and the metadata as JSON text. The body is read with
``torch.load(weights_only=True)``, which unpickles tensors and plain data and refuses anything else, so reading a
file runs no code from it; the checksum catches truncated and corrupt files first. Format 1 pickled the modules: it
is read only with ``allow_pickle=True``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
from pathlib import Path
from typing import Any

import torch as th

from sb3_metashape.common.files import atomic_write_bytes
from sb3_metashape.shaping.architecture import build_network, build_space, describe_network, describe_space
from sb3_metashape.version import __version__

__all__ = ["FIELDS", "PriorFileError", "decode_body", "encode_body", "read_prior_file", "write_prior_file"]

_FORMAT = "sb3_metashape.Prior"
_FORMAT_VERSION = 2
_PICKLED_FORMAT_VERSION = 1  # the networks as pickled modules: unpickling can run code, so only with allow_pickle
_HEADER = re.compile(re.escape(_FORMAT).encode("ascii") + rb" (\d+) sha256=([0-9a-f]{64})")
_NETWORKS = ("features_extractor", "value_head")
#: the fields of a prior that its file holds, by :class:`Prior` attribute name
FIELDS = (*_NETWORKS, "observation_space", "gamma", "normalize_images", "transpose_images", "metadata")


class PriorFileError(ValueError):
    """A file that cannot be loaded as a :class:`Prior` (not a prior, corrupt, truncated, invalid content)."""


def encode_body(fields: dict[str, Any]) -> bytes:
    """The format-2 body of a prior's fields.

    :param fields: the prior's :data:`FIELDS`
    :return: the body, a ``torch.save`` archive of data only
    :raises ValueError: a module outside the architecture registry, or metadata that is not JSON data
    """
    try:
        metadata = json.dumps(fields["metadata"], sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"cannot save a prior whose metadata is not JSON data: {exc}") from exc
    payload = {
        **{name: {"architecture": describe_network(fields[name], name),
                  "state_dict": {key: value.detach().cpu() for key, value in fields[name].state_dict().items()}}
           for name in _NETWORKS},
        "observation_space": describe_space(fields["observation_space"]),
        "gamma": fields["gamma"],
        "normalize_images": fields["normalize_images"],
        "transpose_images": fields["transpose_images"],
        "metadata": metadata,
    }
    buffer = io.BytesIO()
    th.save(payload, buffer)
    return buffer.getvalue()


def _read_payload(body: bytes, weights_only: bool) -> dict[str, Any]:
    """The body's dict, checked for every field.

    :raises ValueError: the body is not a dict of every field; with ``weights_only``, it holds more than tensors and
        plain data
    """
    try:
        payload = th.load(io.BytesIO(body), map_location="cpu", weights_only=weights_only)
    except Exception as exc:  # refused globals (weights_only), or unpickling errors of many types
        raise ValueError(f"the prior's body cannot be read as tensors and plain data, and was not unpickled further: "
                         f"{exc}") from exc
    if not isinstance(payload, dict):
        raise ValueError(f"the prior body is a {type(payload).__name__}, not a dict")
    missing = [key for key in FIELDS if key not in payload]
    if missing:
        raise ValueError(f"prior file lacks {', '.join(missing)}")
    return payload


def decode_body(body: bytes) -> dict[str, Any]:
    """The fields of a format-2 body, as :class:`Prior` takes them: networks built and loaded, the space built, the
    metadata parsed.

    :param body: the body, as :func:`encode_body` wrote it
    :return: the fields
    :raises ValueError, TypeError, KeyError or RuntimeError: a field is missing, mistyped or invalid
    """
    payload = _read_payload(body, weights_only=True)
    if not isinstance(payload["gamma"], float):
        raise ValueError(f"gamma is a {type(payload['gamma']).__name__}, not a float")
    for key in ("normalize_images", "transpose_images"):
        if not isinstance(payload[key], bool):
            raise ValueError(f"{key} is a {type(payload[key]).__name__}, not a bool")
    networks = {}
    for name in _NETWORKS:
        network = build_network(payload[name]["architecture"])
        try:
            network.load_state_dict(payload[name]["state_dict"], strict=True)
        except RuntimeError as exc:
            raise ValueError(f"the weights of {name} do not fit its architecture: {exc}") from exc
        networks[name] = network
    return {**payload, **networks, "observation_space": build_space(payload["observation_space"]),
            "metadata": json.loads(payload["metadata"])}


def write_prior_file(path: str | os.PathLike, body: bytes) -> None:
    """Write the header and ``body`` to ``path``, atomically (a crash mid-write leaves the old file or none).

    :param path: destination; missing folders are created
    :param body: a body from :func:`encode_body`
    """
    header = f"{_FORMAT} {_FORMAT_VERSION} sha256={hashlib.sha256(body).hexdigest()}\n".encode("ascii")
    atomic_write_bytes(path, header + body)


def read_prior_file(path: str | os.PathLike, allow_pickle: bool = False) -> dict[str, Any]:
    """Read and check a prior file: its fields, or an error.

    :param path: the prior file
    :param allow_pickle: also read format 1, whose networks are pickled modules (unpickling runs whatever code the
        file names)
    :return: the fields, as :class:`Prior` takes them
    :raises FileNotFoundError: no file at ``path``
    :raises PriorFileError: not a prior file, truncated or corrupt (checksum mismatch), an unsupported format version,
        format 1 without ``allow_pickle``, a body holding anything but tensors and plain data, missing or invalid
        fields, modules outside the architecture registry
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no prior file at {path}")
    data = path.read_bytes()
    header, newline, body = data.partition(b"\n")
    if not data.startswith(_FORMAT.encode("ascii")):
        raise PriorFileError(f"{path} is not an sb3-metashape prior: files written by Prior.save start with "
                             f"'{_FORMAT}', this one starts with {data[:24]!r}")
    match = _HEADER.fullmatch(header)
    if match is None or not newline:
        raise PriorFileError(f"{path}: malformed or truncated prior header {header[:120]!r}")
    version = int(match.group(1))
    if version not in (_FORMAT_VERSION, _PICKLED_FORMAT_VERSION):
        raise PriorFileError(f"{path}: prior format version {version} is not supported (this sb3-metashape "
                             f"{__version__} reads version {_FORMAT_VERSION}, and {_PICKLED_FORMAT_VERSION} "
                             "with allow_pickle=True)")
    if version == _PICKLED_FORMAT_VERSION and not allow_pickle:
        raise PriorFileError(
            f"{path}: prior format version {version} stores the networks as pickled modules, and unpickling a "
            "file can run any code in it. Load it with Prior.load(path, allow_pickle=True) only if you trust where "
            f"it came from; prior.save(path) then writes it again in format {_FORMAT_VERSION}, which holds tensors "
            "and data only"
        )
    if hashlib.sha256(body).hexdigest() != match.group(2).decode("ascii"):
        raise PriorFileError(f"{path} is truncated or corrupt: its content does not match the checksum in its "
                             f"header ({len(body)} bytes after the header)")
    try:
        return decode_body(body) if version == _FORMAT_VERSION else _read_payload(body, weights_only=False)
    except (TypeError, ValueError, KeyError, RuntimeError) as exc:  # RuntimeError: torch's, on tensors
        raise PriorFileError(f"{path}: {exc}") from exc
