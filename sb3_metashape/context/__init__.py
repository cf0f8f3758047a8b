"""Context-based meta-RL (section 5.6) with MD3QN: PEARL (``PEARLDQN``) and MQL (``MQLDQN``), their
context-conditioned policies, PEARL's posterior and MQL's recurrent context and propensity scores."""

from sb3_metashape.context.mql import HistoryEncoder, PropensityClassifier, effective_sample_size
from sb3_metashape.context.mql_dqn import MQLDQN
from sb3_metashape.context.pearl import ContextEncoder, kl_to_standard_normal, product_of_gaussians
from sb3_metashape.context.pearl_dqn import PEARLDQN, pearl_loss
from sb3_metashape.context.policies import CnnPolicy, ContextMD3QNPolicy, HistoryMD3QNPolicy, MlpPolicy

__all__ = ["CnnPolicy", "ContextEncoder", "ContextMD3QNPolicy", "HistoryEncoder", "HistoryMD3QNPolicy", "MQLDQN",
           "MlpPolicy", "PEARLDQN", "PropensityClassifier",
           "effective_sample_size", "kl_to_standard_normal", "pearl_loss", "product_of_gaussians"]
