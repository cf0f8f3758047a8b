"""``Prior``: a learned potential ``Phi(s) = V_theta(s)`` as one validated, self-describing file.

A prior holds the features extractor and V head of an MD3QN (or any network mapping preprocessed observations to
one value), the observation space it was trained on, gamma, the preprocessing SB3 applied during training (image
scaling, channel order) and metadata (what trained it, its config, the package version). Its file format is
:mod:`sb3_metashape.shaping.prior_file`'s.
"""

from __future__ import annotations

import copy
import os
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.vec_env import VecTransposeImage
from torch import nn
from torch.nn import functional as F

from sb3_metashape.shaping._numpy_mlp import NumpyMLP, numpy_mlp
from sb3_metashape.shaping.prior_file import (FIELDS, PriorFileError, decode_body, encode_body, read_prior_file,
                                              write_prior_file)
from sb3_metashape.version import __version__

__all__ = ["Prior", "PriorFileError", "check_gamma", "describe_space_mismatch", "MEMO_MAX_BYTES", "MEMO_SIZE"]

#: :meth:`Prior.value` remembers the values of observations of at most this many bytes
MEMO_MAX_BYTES = 4096
#: values :meth:`Prior.value` remembers before it starts again from none
MEMO_SIZE = 65536


def check_gamma(gamma: float) -> float:
    """Validate a discount factor.

    :param gamma: the discount factor
    :return: ``gamma`` as a float
    :raises ValueError: ``gamma`` is not a number in (0, 1]
    """
    try:
        value = float(gamma)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"gamma must be a number in (0, 1], got {gamma!r}") from exc
    if not 0.0 < value <= 1.0:  # also rejects NaN
        raise ValueError(f"gamma must lie in (0, 1], got {value}")
    return value


def describe_space_mismatch(expected: spaces.Space, got: spaces.Space) -> str | None:
    """Say how ``got`` differs from ``expected`` (type, shape, dtype, bounds).

    :param expected: the reference space
    :param got: the space to check
    :return: a phrase naming the first difference, or ``None`` if the spaces match
    """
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


def _non_finite(modules: dict[str, nn.Module]) -> str | None:
    """Name the first parameter or buffer holding NaN or inf, or return ``None``."""
    for name, module in modules.items():
        for tensor_name, tensor in [*module.named_parameters(), *module.named_buffers()]:
            if tensor.is_floating_point() and not bool(th.isfinite(tensor).all()):
                return f"non-finite (NaN or inf) values in {name}.{tensor_name}"
    return None


class Prior:
    """A potential function learned by meta-training: ``prior(obs_batch) -> values``, ``prior.value(obs) -> float``.

    .. code-block:: python

        prior = Prior.load("cartpoles_prior.pt")
        values = prior(np.zeros((5, 4), dtype=np.float32))   # shape (5,)
        env = PotentialShapingWrapper(gym.make("CartPole-v1"), prior)

    Batches are evaluated by torch under ``inference_mode``. :meth:`value`, the shaping wrapper's call for one
    observation, evaluates MLP priors on the CPU by numpy matrix-vector products
    (:mod:`sb3_metashape.shaping._numpy_mlp`), every other prior by torch; it remembers the values of observations of
    at most :data:`MEMO_MAX_BYTES` bytes (a maze's or a MiniGrid layout's frames, which an agent sees again and
    again). The value of an observation alone and in a batch agree to float32 rounding (about 1e-7 relative), not
    bit for bit: the kernels depend on the batch size.

    :param features_extractor: module mapping preprocessed observations to features
    :param value_head: module mapping features to one value per observation (shape ``(n,)`` or ``(n, 1)``)
    :param observation_space: the observation space of the env the prior was trained on (as the env emits it)
    :param gamma: discount factor the potential was learned with (the shaping default)
    :param normalize_images: whether image observations are divided by 255 (SB3's ``normalize_images``)
    :param transpose_images: whether channel-last images are moved to channel-first (SB3's ``VecTransposeImage``)
        before the network; ``None`` decides as SB3 does for an image space
    :param metadata: free-form description (algorithm, config, task distribution); the package version is added
    :param device: torch device for evaluation
    :raises ValueError: unsupported observation space, bad gamma, non-finite weights, or networks that do not map an
        observation of the space to one value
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
        if not isinstance(observation_space, (spaces.Box, spaces.Discrete)):
            raise ValueError(f"Prior supports Box and Discrete observation spaces, got {observation_space!r}")
        for name, module in (("features_extractor", features_extractor), ("value_head", value_head)):
            if not isinstance(module, nn.Module):
                raise TypeError(f"{name} must be a torch module, got {type(module).__name__}")
        self.gamma = check_gamma(gamma)
        self.device = th.device(device)
        self.features_extractor = copy.deepcopy(features_extractor).to(self.device).eval().requires_grad_(False)
        self.value_head = copy.deepcopy(value_head).to(self.device).eval().requires_grad_(False)
        problem = _non_finite({"features_extractor": self.features_extractor, "value_head": self.value_head})
        if problem is not None:
            raise ValueError(problem)
        self.observation_space = observation_space
        self.normalize_images = bool(normalize_images)
        channel_last = is_image_space(observation_space) and not is_image_space_channels_first(observation_space)
        self.transpose_images = channel_last if transpose_images is None else bool(transpose_images)
        if self.transpose_images and not channel_last:
            raise ValueError(f"transpose_images=True needs a channel-last image space, got {observation_space}")
        self.network_observation_space = (
            VecTransposeImage.transpose_space(observation_space) if self.transpose_images else observation_space
        )
        # SB3's preprocess_obs, decided once: its image check scans the bounds, which costs more than a small network
        self._scale_images = self.normalize_images and is_image_space(self.network_observation_space)
        self.metadata = dict(metadata or {})
        self.metadata.setdefault("package_version", __version__)
        self._mlp = self._compile_mlp()
        self._forget_values()
        self._probe()

    # --- evaluation -----------------------------------------------------------------------------------
    def __call__(self, observations: np.ndarray) -> np.ndarray:
        """Potential of each observation of a batch.

        :param observations: array of shape ``(n, *observation_space.shape)`` (or the channel-first form of an image
            space, as SB3 feeds CnnPolicy)
        :return: float64 array of shape ``(n,)``
        """
        obs = np.asarray(observations)
        channel_last = self._check_batch(obs)
        if len(obs) == 0:
            return np.zeros(0)
        with th.inference_mode():
            tensor = th.as_tensor(obs, device=self.device)
            if channel_last:
                tensor = tensor.permute(0, 3, 1, 2)
            if isinstance(self.network_observation_space, spaces.Discrete):  # as SB3's preprocess_obs
                tensor = F.one_hot(tensor.long(), num_classes=int(self.network_observation_space.n)).float()
            else:
                tensor = tensor.float() / 255.0 if self._scale_images else tensor.float()
            values = self.value_head(self.features_extractor(tensor))
        if values.numel() != len(obs):
            raise ValueError(f"the value head must give one value per observation, got shape {tuple(values.shape)} "
                             f"for {len(obs)} observations")
        return values.reshape(len(obs)).cpu().numpy().astype(np.float64)

    def value(self, observation: np.ndarray) -> float:
        """Potential of one observation: ``prior(observation[None])[0]`` to float32 rounding (what
        :class:`~sb3_metashape.PotentialShapingWrapper` calls each step).

        :param observation: one observation of :attr:`observation_space` (or its channel-first form)
        :return: the value, a float
        """
        obs = np.asarray(observation)
        if self._mlp is not None and obs.shape == self.observation_space.shape:
            return self._mlp(obs.transpose(2, 0, 1) if self.transpose_images else obs, self._scale_images)
        if obs.nbytes > MEMO_MAX_BYTES:
            return float(self(obs[None])[0])  # torch, and the batch's checks
        version = self._weights_version()
        if version != self._memo_version or len(self._memo) >= MEMO_SIZE:
            self._forget_values(version)
        key = (obs.shape, obs.dtype.str, obs.tobytes())
        value = self._memo.get(key)
        if value is None:
            value = self._memo[key] = float(self(obs[None])[0])
        return value

    def _weights_version(self) -> tuple[int, ...]:
        """torch's version counters of the networks' tensors: an in-place update of a weight changes them."""
        return tuple(tensor._version for module in (self.features_extractor, self.value_head)
                     for tensor in (*module.parameters(), *module.buffers()))

    def _forget_values(self, version: tuple[int, ...] | None = None) -> None:
        """Empty :meth:`value`'s memo (values by observation shape, dtype and bytes), made at weights ``version``."""
        self._memo: dict[tuple[Any, ...], float] = {}
        self._memo_version = version

    def _check_batch(self, obs: np.ndarray) -> bool:
        """Check the batch's shape; return whether it is channel-last images the network takes channel-first."""
        shape = self.observation_space.shape
        if obs.ndim == len(shape) + 1:
            if obs.shape[1:] == shape:
                return self.transpose_images
            if obs.shape[1:] == self.network_observation_space.shape:
                return False
        raise ValueError(
            f"observations of shape {obs.shape} do not match the prior's observation space {shape}: "
            f"expected a batch of shape (n, {', '.join(map(str, shape))})"
        )

    def _compile_mlp(self) -> NumpyMLP | None:
        """The numpy evaluation of one observation, for MLP networks on a Box space on the CPU, else ``None``."""
        if not isinstance(self.observation_space, spaces.Box) or self.device.type != "cpu":
            return None
        return numpy_mlp([self.features_extractor, self.value_head], len(self.network_observation_space.shape))

    def _probe_observation(self) -> np.ndarray:
        """One observation of the space: zeros clipped to the bounds (a Box), the first value (a Discrete)."""
        space = self.observation_space
        if isinstance(space, spaces.Box):
            return np.clip(np.zeros(space.shape), space.low, space.high).astype(space.dtype)
        return np.asarray(space.start, dtype=space.dtype)

    def _probe(self) -> None:
        """Evaluate one observation of the space, so that a prior whose networks do not fit fails now, not later."""
        space = self.observation_space
        probe = self._probe_observation()
        try:
            value = self(probe[None])[0]
        except (RuntimeError, ValueError) as exc:  # torch's shape and dtype errors
            raise ValueError(f"the networks cannot evaluate an observation of {space}: {exc}") from exc
        if not np.isfinite(value):
            raise ValueError(f"the networks give a non-finite value ({value}) for an observation of {space}")
        if self._mlp is not None and not np.isclose(self.value(probe), value, rtol=1e-4, atol=1e-5):
            raise ValueError(f"the numpy evaluation of the networks gives {self.value(probe)} and torch gives {value} "
                             f"for an observation of {space}: a module numpy mistakes for another")

    def check_observation_space(self, observation_space: spaces.Space, what: str = "env") -> None:
        """Check that ``observation_space`` is the prior's, as the env emits it or transposed as SB3 feeds a CNN.

        :param observation_space: the space to check
        :param what: what has the space, for the message
        :raises ValueError: the spaces differ (the message names the difference)
        """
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
        """Move the networks to ``device`` (in place).

        :param device: torch device
        :return: ``self``
        """
        self.device = th.device(device)
        self.features_extractor.to(self.device)
        self.value_head.to(self.device)
        self._mlp = self._compile_mlp()
        self._forget_values()
        return self

    def __getstate__(self) -> dict[str, Any]:
        # The numpy layers are views of the parameters: rebuild them from the copied modules, never copy them. The
        # copy remembers no values: its tensors' version counters start again.
        state = {k: v for k, v in self.__dict__.items() if k not in ("_mlp", "_memo", "_memo_version")}
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._mlp = self._compile_mlp()
        self._forget_values()

    # --- files ----------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write the prior to ``path`` in format 2 (:mod:`~sb3_metashape.shaping.prior_file`), atomically (a crash
        mid-save leaves the old file or none).

        :param path: destination (conventionally ``*.pt``); missing folders are created
        :raises ValueError: the networks hold non-finite values, a module outside the architecture registry
            (:func:`~sb3_metashape.shaping.architecture.register_prior_module`), metadata that is not JSON data, or
            networks that the file would not give back as they are (nothing is written)
        """
        problem = _non_finite({"features_extractor": self.features_extractor, "value_head": self.value_head})
        if problem is not None:
            raise ValueError(f"cannot save a prior with {problem}")
        body = encode_body({name: getattr(self, name) for name in FIELDS})
        self._check_rebuilt(self._from_fields(decode_body(body), self.device))
        write_prior_file(path, body)

    def _check_rebuilt(self, rebuilt: Prior) -> None:
        """Fail unless ``rebuilt`` (this prior through a file) gives this prior's values, bit for bit, on the probe
        observation and 8 seeded samples of the space."""
        sampler = copy.deepcopy(self.observation_space)
        sampler.seed(0)
        observations = np.stack([self._probe_observation(), *(sampler.sample() for _ in range(8))])
        expected, got = self(observations), rebuilt(observations)
        if not np.array_equal(got, expected):
            raise ValueError(f"the prior file would not give back these networks: on the same observations the "
                             f"rebuilt ones give {got[:3]} where these give {expected[:3]}. A registered module's "
                             "arguments miss something that its class's constructor sets")

    @classmethod
    def _from_fields(cls, fields: dict[str, Any], device: th.device | str) -> Prior:
        """The prior of a body's fields (format 1's as unpickled, format 2's decoded).

        :raises ValueError or TypeError: invalid fields
        """
        if not isinstance(fields["metadata"], dict):
            raise ValueError(f"metadata is a {type(fields['metadata']).__name__}, not a dict")
        return cls(
            fields["features_extractor"],
            fields["value_head"],
            fields["observation_space"],
            fields["gamma"],
            normalize_images=fields["normalize_images"],
            transpose_images=fields["transpose_images"],
            metadata=fields["metadata"],
            device=device,
        )

    @classmethod
    def load(cls, path: str | os.PathLike, device: th.device | str = "cpu", allow_pickle: bool = False) -> Prior:
        """Load and validate a prior written by :meth:`save`: either the whole prior or an error, nothing half-loaded.

        :param path: the prior file
        :param device: torch device for evaluation
        :param allow_pickle: also load format 1, whose networks are pickled modules. Unpickling runs whatever code
            the file names, so pass it only for files you trust; ``save`` then writes them again in format 2
        :return: the prior
        :raises FileNotFoundError: no file at ``path``
        :raises PriorFileError: not a prior file, truncated or corrupt (checksum mismatch), an unsupported format
            version, format 1 without ``allow_pickle``, a body holding anything but tensors and plain data, missing
            or invalid fields, modules outside the architecture registry, non-finite weights, gamma outside (0, 1],
            networks that do not fit the observation space
        """
        fields = read_prior_file(path, allow_pickle=allow_pickle)
        try:
            return cls._from_fields(fields, device)
        except (TypeError, ValueError, RuntimeError) as exc:  # RuntimeError: torch's, on format 1's modules
            raise PriorFileError(f"{path}: {exc}") from exc

    def __repr__(self) -> str:
        return (f"Prior(observation_space={self.observation_space}, gamma={self.gamma}, "
                f"trained_by={self.metadata.get('algorithm')})")
