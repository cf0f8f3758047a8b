"""Features extractors for small image observations.

SB3's ``NatureCNN`` starts with an 8x8 convolution of stride 4 and needs images of at least 36x36 pixels;
:class:`MazeCNN` keeps the spatial size with 3x3 convolutions so that it takes the 8x8 grid mazes.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import torch as th
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

__all__ = ["MazeCNN"]


class MazeCNN(BaseFeaturesExtractor):
    """A small CNN for small channel-first images: 3x3 convolutions with padding 1 (ReLU after each), flatten, then
    a linear layer with ReLU to ``features_dim``.

    Like ``NatureCNN`` it expects channel-first images: ``CnnPolicy`` transposes channel-last ones with
    ``VecTransposeImage`` (SB3 guesses the channel axis as the smallest one, so a maze needs ``size >= 4``) and,
    with ``normalize_images=True``, feeds floats in ``[0, 1]``.

    :param observation_space: the (channel-first) image observation space
    :param features_dim: number of features extracted
    :param channels: output channels of each convolution
    :param normalized_image: whether the images are already normalised floats (skips the uint8/[0, 255] check)
    """

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        features_dim: int = 256,
        channels: Sequence[int] = (32, 64, 64),
        normalized_image: bool = False,
    ) -> None:
        if not is_image_space(observation_space, check_channels=False, normalized_image=normalized_image):
            raise ValueError(
                "MazeCNN takes image observations (uint8 in [0, 255], or floats with normalized_image=True), "
                f"got {observation_space}"
            )
        if not is_image_space_channels_first(observation_space):
            raise ValueError(
                f"MazeCNN takes channel-first images, got shape {observation_space.shape}: transpose them "
                "(CnnPolicy does so with VecTransposeImage)"
            )
        if features_dim < 1 or len(channels) < 1 or min(channels) < 1:
            raise ValueError(f"need features_dim >= 1 and positive channels, got {features_dim}, {channels}")
        super().__init__(observation_space, features_dim)
        in_channels, height, width = observation_space.shape
        layers: list[nn.Module] = []
        for out_channels in channels:
            layers += [nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1), nn.ReLU()]
            in_channels = out_channels
        self.cnn = nn.Sequential(*layers, nn.Flatten())
        self.linear = nn.Sequential(nn.Linear(in_channels * height * width, features_dim), nn.ReLU())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.linear(self.cnn(observations))
