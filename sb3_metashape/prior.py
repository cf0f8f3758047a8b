"""``Prior``: a learned potential ``Phi(s) = V_theta(s)`` as one validated, self-describing file.

A prior holds the features extractor and V head of an MD3QN (or any network mapping preprocessed observations to
one value), the observation space it was trained on, gamma, the preprocessing SB3 applied during training (image
scaling, channel order) and metadata (what trained it, its config, the package version).
"""

from __future__ import annotations

import copy
import io
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space, preprocess_obs
from stable_baselines3.common.vec_env import VecTransposeImage
from torch import nn

from sb3_metashape.files import atomic_write_bytes
from sb3_metashape.version import __version__

__all__ = ["Prior", "PriorFileError", "check_gamma"]

_FORMAT = "sb3_metashape.Prior"
_FORMAT_VERSION = 1
_REQUIRED_KEYS = ("features_extractor", "value_head", "observation_space", "gamma", "normalize_images",
                  "transpose_images", "metadata")


class PriorFileError(ValueError):
    """A file that cannot be loaded as a :class:`Prior` (not a prior, corrupt, truncated, non-finite weights)."""


def check_gamma(gamma: float) -> float:
    """Return ``gamma`` as a float if it lies in (0, 1], else raise ``ValueError``."""
    gamma = float(gamma)
    if not (0.0 < gamma <= 1.0) or math.isnan(gamma):
        raise ValueError(f"gamma must lie in (0, 1], got {gamma}")
    return gamma


def _check_finite(modules: dict[str, nn.Module], where: str) -> None:
    for name, module in modules.items():
        for pname, tensor in list(module.named_parameters()) + list(module.named_buffers()):
            if tensor.is_floating_point() and not bool(th.isfinite(tensor).all()):
                raise PriorFileError(f"{where}: non-finite (NaN or inf) values in {name}.{pname}")


def describe_space_mismatch(expected: spaces.Space, got: spaces.Space) -> str | None:
    """A sentence naming how ``got`` differs from ``expected`` (type, shape, dtype, bounds), or ``None``."""
    if type(expected) is not type(got):
        return f"space type {type(got).__name__} != {type(expected).__name__}"
    if isinstance(expected, spaces.Box):
        if expected.shape != got.shape:
            return f"shape {got.shape} != {expected.shape}"
        if expected.dtype != got.dtype:
            return f"dtype {got.dtype} != {expected.dtype}"
        if not (np.array_equal(expected.low, got.low) and np.array_equal(expected.high, got.high)):
            return "bounds (low/high) differ"
        return None
    return None if expected == got else f"{got} != {expected}"


class Prior:
    """A potential function learned by meta-training: ``prior(obs_batch) -> values``.

    .. code-block:: python

        prior = Prior.load("cartpoles_prior.pt")
        values = prior(np.zeros((5, 4), dtype=np.float32))   # shape (5,)
        env = PotentialShapingWrapper(gym.make("CartPole-v1"), prior)

    :param features_extractor: module mapping preprocessed observations to features
    :param value_head: module mapping features to one value per observation (shape ``(n,)`` or ``(n, 1)``)
    :param observation_space: the observation space of the env the prior was trained on (as the env emits it)
    :param gamma: discount factor the potential was learned with (the shaping default)
    :param normalize_images: whether image observations are divided by 255 (SB3's ``normalize_images``)
    :param transpose_images: whether channel-last images are moved to channel-first (SB3's ``VecTransposeImage``)
        before the network; ``None`` decides as SB3 does for an image space
    :param metadata: free-form description (algorithm, config, task distribution); the package version is added
    :param device: torch device for evaluation
    """

    def __init__(
        self,
        features_extractor: nn.Module,
        value_head: nn.Module,
        observation_space: spaces.Space,
        gamma: float,
        normalize_images: bool = True,
        transpose_images: bool | None = None,
        metadata: dict[str, Any] | None = None,
        device: th.device | str = "cpu",
    ) -> None:
        if not isinstance(observation_space, spaces.Space):
            raise PriorFileError(f"observation_space must be a gymnasium Space, got {type(observation_space).__name__}")
        if not isinstance(observation_space, (spaces.Box, spaces.Discrete)):
            raise ValueError(f"Prior supports Box and Discrete observation spaces, got {observation_space}")
        self.gamma = check_gamma(gamma)
        self.device = th.device(device)
        self.features_extractor = copy.deepcopy(features_extractor).to(self.device).eval()
        self.value_head = copy.deepcopy(value_head).to(self.device).eval()
        for module in (self.features_extractor, self.value_head):
            module.requires_grad_(False)
        _check_finite({"features_extractor": self.features_extractor, "value_head": self.value_head}, "Prior")
        self.observation_space = observation_space
        self.normalize_images = bool(normalize_images)
        if transpose_images is None:
            transpose_images = is_image_space(observation_space, check_channels=False) and not _channels_first(
                observation_space
            )
        self.transpose_images = bool(transpose_images)
        self.network_observation_space = (
            VecTransposeImage.transpose_space(observation_space) if self.transpose_images else observation_space
        )
        self.metadata = dict(metadata or {})
        self.metadata.setdefault("package_version", __version__)

    # --- evaluation -----------------------------------------------------------------------------------
    def __call__(self, observations: np.ndarray) -> np.ndarray:
        """Potential of each observation of a batch.

        :param observations: array of shape ``(n, *observation_space.shape)`` (or the channel-first form of an image
            space, as SB3 feeds CnnPolicy)
        :return: float64 array of shape ``(n,)``
        """
        obs = np.asarray(observations)
        shape = self.observation_space.shape
        if obs.shape[1:] == shape:
            if self.transpose_images:
                obs = np.transpose(obs, (0, 3, 1, 2))
        elif obs.shape[1:] != self.network_observation_space.shape:
            raise ValueError(
                f"observations of shape {obs.shape} do not match the prior's observation space {shape}: "
                f"expected a batch of shape (n, {', '.join(map(str, shape))})"
            )
        with th.no_grad():
            tensor = preprocess_obs(th.as_tensor(obs, device=self.device), self.network_observation_space,
                                    self.normalize_images)
            values = self.value_head(self.features_extractor(tensor)).reshape(len(obs))
        return values.cpu().numpy().astype(np.float64)

    def check_observation_space(self, observation_space: spaces.Space, what: str = "env") -> None:
        """Raise ``ValueError`` naming the difference if ``observation_space`` is not the prior's (raw or transposed)."""
        problem = describe_space_mismatch(self.observation_space, observation_space)
        if problem is not None and self.transpose_images:
            if describe_space_mismatch(self.network_observation_space, observation_space) is None:
                return
        if problem is not None:
            raise ValueError(
                f"the {what}'s observation space does not match the prior's: {problem} "
                f"(prior trained on {self.observation_space}, {what} has {observation_space})"
            )

    def to(self, device: th.device | str) -> Prior:
        """Move the networks to ``device`` (in place) and return ``self``."""
        self.device = th.device(device)
        self.features_extractor.to(self.device)
        self.value_head.to(self.device)
        return self

    # --- files ----------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write the prior to ``path`` atomically (a crash mid-save leaves the old file or none, never half a file)."""
        path = Path(path)
        payload = {
            "format": _FORMAT,
            "format_version": _FORMAT_VERSION,
            "features_extractor": self.features_extractor.cpu(),
            "value_head": self.value_head.cpu(),
            "observation_space": self.observation_space,
            "gamma": self.gamma,
            "normalize_images": self.normalize_images,
            "transpose_images": self.transpose_images,
            "metadata": self.metadata,
        }
        buffer = io.BytesIO()
        th.save(payload, buffer)
        self.to(self.device)
        atomic_write_bytes(path, buffer.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike, device: th.device | str = "cpu") -> Prior:
        """Load and validate a prior written by :meth:`save`.

        :raises FileNotFoundError: no file at ``path``
        :raises PriorFileError: not a prior, truncated or corrupt, missing fields, non-finite weights, bad gamma
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no prior file at {path}")
        try:
            # Priors hold pickled modules, as SB3 zips hold pickled objects: load only files you trust.
            payload = th.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:  # torch raises many types for a damaged zip or pickle
            raise PriorFileError(f"{path} is not a readable prior file (corrupt or truncated?): {exc}") from exc
        if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
            raise PriorFileError(f"{path} is not an sb3-metashape prior (no '{_FORMAT}' format marker)")
        if payload.get("format_version") != _FORMAT_VERSION:
            raise PriorFileError(f"{path}: unsupported prior format version {payload.get('format_version')!r}")
        missing = [key for key in _REQUIRED_KEYS if key not in payload]
        if missing:
            raise PriorFileError(f"{path}: prior file lacks {', '.join(missing)}")
        for key in ("features_extractor", "value_head"):
            if not isinstance(payload[key], nn.Module):
                raise PriorFileError(f"{path}: {key} is a {type(payload[key]).__name__}, not a torch module")
        _check_finite({k: payload[k] for k in ("features_extractor", "value_head")}, str(path))
        try:
            gamma = check_gamma(payload["gamma"])
        except (TypeError, ValueError) as exc:
            raise PriorFileError(f"{path}: {exc}") from exc
        return cls(
            payload["features_extractor"],
            payload["value_head"],
            payload["observation_space"],
            gamma,
            normalize_images=payload["normalize_images"],
            transpose_images=payload["transpose_images"],
            metadata=payload["metadata"],
            device=device,
        )

    def __repr__(self) -> str:
        return f"Prior(observation_space={self.observation_space}, gamma={self.gamma}, trained_by={self.metadata.get('algorithm')})"


def _channels_first(space: spaces.Space) -> bool:
    from stable_baselines3.common.preprocessing import is_image_space_channels_first

    return is_image_space_channels_first(space)  # type: ignore[arg-type]

