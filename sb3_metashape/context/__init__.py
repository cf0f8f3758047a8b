"""Context-based meta-RL (section 5.6): PEARL with MD3QN (``PEARLDQN``, its context-conditioned policies) and MQL's
propensity scores."""

from sb3_metashape.context.mql import PropensityClassifier, effective_sample_size
from sb3_metashape.context.pearl import ContextEncoder, kl_to_standard_normal, product_of_gaussians
from sb3_metashape.context.pearl_dqn import PEARLDQN, pearl_loss
from sb3_metashape.context.policies import CnnPolicy, ContextMD3QNPolicy, MlpPolicy

__all__ = ["CnnPolicy", "ContextEncoder", "ContextMD3QNPolicy", "MlpPolicy", "PEARLDQN", "PropensityClassifier",
           "effective_sample_size", "kl_to_standard_normal", "pearl_loss", "product_of_gaussians"]
