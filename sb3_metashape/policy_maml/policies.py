"""Networks of POLICY-BASED MAML: SB3's actor-critic policies, and the actor alone as a module of its own parameters."""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticCnnPolicy, ActorCriticPolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from torch import nn

__all__ = ["MlpPolicy", "CnnPolicy", "PolicyLogits"]

MlpPolicy = ActorCriticPolicy
CnnPolicy = ActorCriticCnnPolicy


class PolicyLogits(nn.Module):
    """The actor of an SB3 :class:`~stable_baselines3.common.policies.ActorCriticPolicy` over a ``Discrete`` action
    space: observations -> action logits.

    It holds the policy's own actor modules (features extractor, policy MLP, action head), so its
    ``named_parameters()`` are the actor's parameters, shared with the policy, and the critic's are not among them:
    ``functional_call(PolicyLogits(policy), params, (obs,))`` evaluates the actor at other parameters.

    :param policy: the actor-critic policy
    :raises ValueError: an action space that is not ``Discrete``
    """

    def __init__(self, policy: ActorCriticPolicy) -> None:
        super().__init__()
        if not isinstance(policy.action_space, spaces.Discrete):
            raise ValueError(f"policy-based MAML here needs a Discrete action space, got {policy.action_space}")
        self.features_extractor = policy.pi_features_extractor
        self.policy_net = policy.mlp_extractor.policy_net
        self.action_net = policy.action_net
        self.observation_space = policy.observation_space
        self.normalize_images = policy.normalize_images

    def forward(self, observations: th.Tensor) -> th.Tensor:
        features = self.features_extractor(preprocess_obs(observations, self.observation_space,
                                                          normalize_images=self.normalize_images))
        return self.action_net(self.policy_net(features))
