"""LIRPG-META (Zheng et al. 2020): a meta-learned intrinsic reward that replaces the task's, the on-policy baseline of
the shaping-only case."""

from sb3_metashape.lirpg.lirpg_meta import LIRPGMeta, discounted_returns
from sb3_metashape.lirpg.wrappers import IntrinsicReward, IntrinsicRewardWrapper

__all__ = ["LIRPGMeta", "IntrinsicReward", "IntrinsicRewardWrapper", "discounted_returns"]
