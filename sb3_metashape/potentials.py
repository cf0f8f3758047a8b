"""Baseline potentials of the paper's section 5.2 ablation: random noise and a random network."""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, NatureCNN

from sb3_metashape.policies import MD3QNetwork
from sb3_metashape.prior import Prior

__all__ = ["RandomNoisePotential", "RandomNetworkPotential"]


class RandomNoisePotential:
    """RANDOM NOISE SHAPING: a fresh Gaussian ``Phi(s) ~ N(0, scale^2)`` each time a potential is needed.

    :param scale: standard deviation of the noise
    :param seed: seed of the noise generator
    """

    def __init__(self, scale: float = 1.0, seed: int | None = None) -> None:
        if scale < 0:
            raise ValueError(f"scale must be >= 0, got {scale}")
        self.scale = float(scale)
        self.rng = np.random.default_rng(seed)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        return self.rng.normal(0.0, self.scale, size=len(observations))


def RandomNetworkPotential(  # noqa: N802 - a factory that reads as the baseline's name
    observation_space: spaces.Space,
    seed: int | None = None,
    gamma: float = 0.99,
    n_actions: int = 2,
    features_extractor_class: type[BaseFeaturesExtractor] | None = None,
    net_arch: list[int] | None = None,
) -> Prior:
    """RANDOM NETWORK SHAPING: the V head of a randomly initialised MD3QN, as a :class:`~sb3_metashape.Prior`.

    :param observation_space: observation space of the env (as it emits it)
    :param seed: seed of the initialisation
    :param gamma: discount carried by the prior
    :param n_actions: size of the (unused) advantage head
    :param features_extractor_class: features extractor; NatureCNN for images, flatten otherwise
    :param net_arch: trunk hidden layers (default ``[32, 32]`` for flat observations, ``[]`` behind a CNN)
    """
    image = is_image_space(observation_space, check_channels=False)
    extractor_class = features_extractor_class or (NatureCNN if image else FlattenExtractor)
    network_space = observation_space
    if image and observation_space.shape[-1] in (1, 3, 4):  # SB3 feeds CNNs channel-first
        h, w, c = observation_space.shape
        network_space = spaces.Box(0, 255, (c, h, w), dtype=observation_space.dtype)
    if net_arch is None:
        net_arch = [32, 32] if extractor_class is FlattenExtractor else []
    with th.random.fork_rng():
        th.manual_seed(0 if seed is None else seed)
        extractor = extractor_class(network_space)
        network = MD3QNetwork(network_space, spaces.Discrete(n_actions), extractor, extractor.features_dim, net_arch)
    features_extractor, value_head = network.prior_modules()
    return Prior(features_extractor, value_head, observation_space, gamma, transpose_images=network_space is not observation_space,
                 metadata={"algorithm": "RandomNetworkPotential", "seed": seed})
