"""sb3-metashape: meta-learned potential-based reward shaping for Stable-Baselines3.

``import sb3_metashape`` changes no global torch setting.
"""

from sb3_metashape.meta_dqn import MetaDQN, NaiveAveragingDQN
from sb3_metashape.meta_test import AdaptiveShapingDQN, VanillaMAMLDQN
from sb3_metashape.rainbow import Rainbow
from sb3_metashape.shaping import (
    OuterEpisodeStatisticsWarning,
    PotentialShapingWrapper,
    Prior,
    PriorFileError,
    VecPotentialShaping,
)
from sb3_metashape.version import __version__

__all__ = [
    "AdaptiveShapingDQN",
    "VanillaMAMLDQN",
    "MetaDQN",
    "NaiveAveragingDQN",
    "OuterEpisodeStatisticsWarning",
    "Prior",
    "PriorFileError",
    "Rainbow",
    "PotentialShapingWrapper",
    "VecPotentialShaping",
    "__version__",
]
