"""POLICY-BASED MAML (MAML-RL, Finn, Abbeel and Levine 2017): the on-policy baseline of the adaptation case."""

from sb3_metashape.policy_maml.policies import CnnPolicy, MlpPolicy, PolicyLogits
from sb3_metashape.policy_maml.policy_maml import PolicyMAML

__all__ = ["PolicyMAML", "PolicyLogits", "MlpPolicy", "CnnPolicy"]
