"""Baseline potentials: random noise and a random network (the section 5.2 ablation), the hand-designed maze
distances (section 5.4), the maze's true ``V*`` (ORACLE, the limit) and any potential at another scale."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, NatureCNN
from stable_baselines3.common.vec_env import VecTransposeImage

from sb3_metashape.shaping.prior import Prior
from sb3_metashape.shaping.wrappers import Potential
from sb3_metashape.tasks.base import Task
from sb3_metashape.tasks.mazes import AGENT, GOAL, GridMazes

__all__ = ["RandomNoisePotential", "RandomNetworkPotential", "manhattan_potential", "euclidean_potential",
           "OraclePotential", "ScaledPotential"]


class RandomNoisePotential:
    """RANDOM NOISE SHAPING: a fresh Gaussian ``Phi(s) ~ N(0, scale^2)`` each time a potential is needed.

    It carries no gamma: pass one to the shaping wrapper. The values depend on the order and batch sizes of the
    calls, not on the observations: a wrapper that evaluates one observation per call and one that batches draw
    different (equally distributed) noise.

    :param scale: standard deviation of the noise
    :param seed: seed of the noise generator (``None``: fresh entropy)
    """

    def __init__(self, scale: float = 1.0, seed: int | None = None) -> None:
        if not float(scale) >= 0.0:  # also rejects NaN
            raise ValueError(f"scale must be >= 0, got {scale}")
        self.scale = float(scale)
        self.rng = np.random.default_rng(seed)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        """One independent draw per observation.

        :param observations: batch of shape ``(n, *obs_shape)``
        :return: float64 array of shape ``(n,)``
        """
        return self.rng.normal(0.0, self.scale, size=len(observations))


def RandomNetworkPotential(  # noqa: N802 - a factory that reads as the baseline's name
    observation_space: spaces.Space,
    seed: int | None = None,
    gamma: float = 0.99,
    n_actions: int = 2,
    features_extractor_class: type[BaseFeaturesExtractor] | None = None,
    net_arch: list[int] | None = None,
    features_extractor_kwargs: dict[str, Any] | None = None,
) -> Prior:
    """RANDOM NETWORK SHAPING: the V head of a randomly initialised MD3QN, as a :class:`~sb3_metashape.Prior`.

    The network is the one ``MD3QNPolicy`` would build for ``observation_space`` (channel-last images are fed
    channel-first, as SB3 does), initialised from ``seed`` without touching torch's global random state.

    :param observation_space: observation space of the env (as it emits it)
    :param seed: seed of the initialisation (``None``: a fresh seed, recorded in ``metadata["seed"]``)
    :param gamma: discount carried by the prior
    :param n_actions: size of the (unused) advantage head
    :param features_extractor_class: features extractor; NatureCNN for images, flatten otherwise
    :param net_arch: trunk hidden layers (default ``[32, 32]`` for flat observations, ``[]`` behind a CNN)
    :param features_extractor_kwargs: keyword arguments of the features extractor (as in SB3's ``policy_kwargs``)
    :return: the prior
    """
    from sb3_metashape.meta_dqn.policies import MD3QNetwork  # the network MD3QN builds; meta_dqn imports shaping

    image = is_image_space(observation_space)
    extractor_class = features_extractor_class or (NatureCNN if image else FlattenExtractor)
    network_space = observation_space
    if image and not is_image_space_channels_first(observation_space):  # as SB3's VecTransposeImage
        network_space = VecTransposeImage.transpose_space(observation_space)
    if net_arch is None:
        net_arch = [32, 32] if extractor_class is FlattenExtractor else []
    with th.random.fork_rng(devices=[]):
        seed = th.seed() if seed is None else seed
        th.manual_seed(seed)
        extractor = extractor_class(network_space, **(features_extractor_kwargs or {}))
        network = MD3QNetwork(network_space, spaces.Discrete(n_actions), extractor, extractor.features_dim, net_arch)
    features_extractor, value_head = network.prior_modules()
    return Prior(features_extractor, value_head, observation_space, gamma,
                 transpose_images=network_space is not observation_space,
                 metadata={"algorithm": "RandomNetworkPotential", "seed": seed})


# --- hand-designed potentials (section 5.4) -------------------------------------------------------------
def _agent_goal_offsets(obs: np.ndarray) -> tuple[np.ndarray, int]:
    """``(row, col)`` offsets from goal to agent read from an observation batch ``(n, size, size, 3)``, and ``size``."""
    obs = np.asarray(obs)
    if obs.ndim != 4 or obs.shape[1] != obs.shape[2] or obs.shape[3] != 3:
        raise ValueError(f"expected a channel-last maze observation batch (n, size, size, 3), got shape {obs.shape}")
    n, size = obs.shape[0], obs.shape[1]
    flat = obs.reshape(n, size * size, 3)
    agent = np.stack(np.divmod(flat[:, :, AGENT].argmax(axis=1), size), axis=-1)
    goal = np.stack(np.divmod(flat[:, :, GOAL].argmax(axis=1), size), axis=-1)
    return agent - goal, size


def manhattan_potential(obs: np.ndarray) -> np.ndarray:
    """``-L1(agent, goal) / (2 (size - 1))`` for each maze observation of a batch: in ``[-1, 0]``, 0 at the goal.

    :param obs: channel-last observations, shape ``(n, size, size, 3)`` (uint8 or normalised floats)
    :return: ``n`` potentials (float32)
    """
    offsets, size = _agent_goal_offsets(obs)
    return (-np.abs(offsets).sum(axis=1) / (2.0 * (size - 1))).astype(np.float32)


def euclidean_potential(obs: np.ndarray) -> np.ndarray:
    """``-L2(agent, goal) / (sqrt(2) (size - 1))`` for each maze observation of a batch: in ``[-1, 0]``.

    :param obs: channel-last observations, shape ``(n, size, size, 3)`` (uint8 or normalised floats)
    :return: ``n`` potentials (float32)
    """
    offsets, size = _agent_goal_offsets(obs)
    return (-np.sqrt((offsets**2).sum(axis=1)) / (np.sqrt(2.0) * (size - 1))).astype(np.float32)


# --- references: the true values, and a potential's scale -----------------------------------------------------
class OraclePotential:
    """ORACLE shaping: ``Phi = V*`` of a maze (Theorem 1's best potential), read at the agent's cell.

    It carries the maze distribution's gamma, the one ``V*`` discounts with:

    >>> from sb3_metashape import PotentialShapingWrapper
    >>> from sb3_metashape.tasks import GridMazes
    >>> task = GridMazes().task(0)
    >>> env = PotentialShapingWrapper(task.make_env(), OraclePotential(task))

    :param task: a :class:`~sb3_metashape.tasks.GridMazes` task, whose
        :meth:`~sb3_metashape.tasks.GridMazes.optimal_values` are the potential
    """

    def __init__(self, task: Task) -> None:
        self.values = GridMazes.optimal_values(task)
        self.gamma = task.distribution.gamma

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        """``V*`` at the agent's cell of each observation.

        :param observations: channel-last maze observations, shape ``(n, size, size, 3)``
        :return: ``n`` values
        """
        agent = np.asarray(observations)[..., AGENT] > 0
        flat = agent.reshape(len(agent), -1).argmax(axis=1)
        return self.values.reshape(-1)[flat]


class ScaledPotential:
    """``Phi = c * potential``: the same ranks of states at another scale, still a potential, so shaping by it keeps
    the optimal policies. It carries the potential's ``gamma`` if it has one (a :class:`~sb3_metashape.Prior` does).

    >>> from sb3_metashape.tasks import GridMazes
    >>> task = GridMazes().task(0)
    >>> half_v_star = ScaledPotential(OraclePotential(task), 0.5)   # perfect ranks, half the scale

    :param potential: the potential to scale: a :class:`~sb3_metashape.Prior` or a callable on observation batches
    :param scale: the factor ``c``, a finite number
    """

    def __init__(self, potential: Potential, scale: float) -> None:
        if not np.isfinite(scale):
            raise ValueError(f"scale must be a finite number, got {scale}")
        self.potential = potential
        self.scale = float(scale)
        self.gamma = getattr(potential, "gamma", None)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        """``c`` times the potential of each observation.

        :param observations: a batch of observations
        :return: the scaled values
        """
        return self.scale * np.asarray(self.potential(observations))
