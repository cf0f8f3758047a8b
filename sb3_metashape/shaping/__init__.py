"""Potential-based reward shaping (the paper's Definition 1): the wrappers, the saved prior ``V_theta``, the
baseline potentials and the references (``V*``, a potential at another scale)."""

from sb3_metashape.shaping.potentials import (
    OraclePotential,
    RandomNetworkPotential,
    RandomNoisePotential,
    ScaledPotential,
    euclidean_potential,
    manhattan_potential,
)
from sb3_metashape.shaping.architecture import register_prior_module
from sb3_metashape.shaping.prior import Prior, PriorFileError
from sb3_metashape.shaping.wrappers import (
    OuterEpisodeStatisticsWarning,
    Potential,
    PotentialShapingWrapper,
    VecPotentialShaping,
    shaped_reward,
)

__all__ = [
    "OraclePotential",
    "OuterEpisodeStatisticsWarning",
    "Potential",
    "PotentialShapingWrapper",
    "Prior",
    "PriorFileError",
    "RandomNetworkPotential",
    "RandomNoisePotential",
    "ScaledPotential",
    "VecPotentialShaping",
    "euclidean_potential",
    "manhattan_potential",
    "register_prior_module",
    "shaped_reward",
]
