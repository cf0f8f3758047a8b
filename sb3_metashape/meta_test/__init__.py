"""Meta-testing from a meta-learned theta: Algorithm 2 (``AdaptiveShapingDQN``), VANILLA MAML, PEARL's posterior
inference (``PEARLMetaTestDQN``; with Algorithm 2, ``PEARLAdaptiveShapingDQN``), MQL's reweighted adaptation
(``MQLMetaTestDQN``; with Algorithm 2, ``MQLAdaptiveShapingDQN``), and the policy-gradient steps of POLICY-BASED MAML (``PolicyGradient``)."""

from sb3_metashape.meta_test.adaptive_dqn import AdaptiveShapingDQN, shaped_n_step_reward
from sb3_metashape.meta_test.base import MetaTestDQN
from sb3_metashape.meta_test.mql import MQLAdaptiveShapingDQN, MQLMetaTestDQN
from sb3_metashape.meta_test.pearl import PEARLAdaptiveShapingDQN, PEARLMetaTestDQN
from sb3_metashape.meta_test.policy_gradient import PolicyGradient
from sb3_metashape.meta_test.vanilla_maml import VanillaMAMLDQN

__all__ = ["AdaptiveShapingDQN", "MQLAdaptiveShapingDQN", "MQLMetaTestDQN", "MetaTestDQN",
           "PEARLAdaptiveShapingDQN", "PEARLMetaTestDQN", "PolicyGradient", "VanillaMAMLDQN", "shaped_n_step_reward"]
