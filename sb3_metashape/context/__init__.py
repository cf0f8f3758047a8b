"""Context-based meta-RL (section 5.6): PEARL's probabilistic context and MQL's propensity scores."""

from sb3_metashape.context.mql import PropensityClassifier, effective_sample_size
from sb3_metashape.context.pearl import ContextEncoder, kl_to_standard_normal, product_of_gaussians

__all__ = ["ContextEncoder", "PropensityClassifier", "effective_sample_size", "kl_to_standard_normal",
           "product_of_gaussians"]
