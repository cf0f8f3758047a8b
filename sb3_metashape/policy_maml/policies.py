"""Networks of the on-policy methods: SB3's actor-critic policies, the actor alone as a module of its own
parameters, and an MLP on transitions."""

from __future__ import annotations

import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticCnnPolicy, ActorCriticPolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from torch import nn

__all__ = ["MlpPolicy", "CnnPolicy", "PolicyLogits", "TransitionMLP"]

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


class TransitionMLP(nn.Module):
    """A function of a transition ``(s, a, s')``: an MLP on the flattened (preprocessed) ``s`` and ``s'`` and a
    one-hot ``a`` (NORML's learned advantage, LIRPG-META's intrinsic reward). Seeing ``s'`` lets it tell tasks
    apart by their dynamics without rewards.

    :param observation_space: the (algorithm's) observation space
    :param n_actions: number of discrete actions
    :param net_arch: hidden layer sizes
    :param normalize_images: scale image observations to [0, 1] first, as the policy does
    """

    def __init__(self, observation_space: spaces.Space, n_actions: int, net_arch: tuple[int, ...] = (64, 64),
                 normalize_images: bool = True) -> None:
        super().__init__()
        self.observation_space, self.n_actions, self.normalize_images = observation_space, n_actions, normalize_images
        sizes = [2 * spaces.flatdim(observation_space) + n_actions, *net_arch]
        layers: list[nn.Module] = []
        for n_in, n_out in zip(sizes, sizes[1:]):
            layers += [nn.Linear(n_in, n_out), nn.Tanh()]
        self.net = nn.Sequential(*layers, nn.Linear(sizes[-1], 1))

    def _flat(self, observations: th.Tensor) -> th.Tensor:
        flat = preprocess_obs(observations, self.observation_space, normalize_images=self.normalize_images)
        return flat.reshape(*observations.shape[: observations.dim() - len(self.observation_space.shape)], -1)

    def forward(self, observations: th.Tensor, actions: th.Tensor, next_observations: th.Tensor) -> th.Tensor:
        inputs = [self._flat(observations), F.one_hot(actions.long(), self.n_actions).float(),
                  self._flat(next_observations)]
        return self.net(th.cat(inputs, dim=-1)).squeeze(-1)
