"""POLICY-BASED MAML (MAML-RL, Finn, Abbeel and Levine 2017) and NORML (Yang et al. 2019): the on-policy baselines of
the adaptation case."""

from sb3_metashape.policy_maml.norml import NoRML
from sb3_metashape.policy_maml.policies import CnnPolicy, MlpPolicy, PolicyLogits, TransitionMLP
from sb3_metashape.policy_maml.policy_maml import PolicyMAML

__all__ = ["PolicyMAML", "NoRML", "TransitionMLP", "PolicyLogits", "MlpPolicy", "CnnPolicy"]
