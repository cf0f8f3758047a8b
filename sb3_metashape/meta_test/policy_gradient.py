"""``PolicyGradient``: meta-testing of POLICY-BASED MAML, its inner policy-gradient step repeated on the new task."""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import torch as th
from stable_baselines3 import A2C
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import GymEnv

from sb3_metashape.policy_maml import PolicyMAML

__all__ = ["PolicyGradient"]

SelfPolicyGradient = TypeVar("SelfPolicyGradient", bound="PolicyGradient")


class PolicyGradient(A2C):
    """Vanilla policy gradient: every ``n_steps`` env steps, one SGD step of size ``learning_rate`` on
    ``-mean_t log pi(a_t|s_t) A_t`` over those steps (REINFORCE with a baseline, the inner step of
    :class:`~sb3_metashape.policy_maml.PolicyMAML`), the advantages normalised over the steps. The baseline is the
    value head as it came (``vf_coef = 0``), as in the inner step of meta-training.

    It is SB3's A2C with SGD, no entropy bonus, no value loss, no gradient clipping, and ``learning_starts``: the
    rollouts of the first ``learning_starts`` env steps are not learned from, so that its env interactions and
    updates count as those of an off-policy agent with the same ``learning_starts`` and ``n_steps`` env steps per
    gradient step.

    .. code-block:: python

        from sb3_metashape.meta_test import PolicyGradient

        agent = PolicyGradient.from_meta("policy_maml.zip", test_task.make_env(), n_steps=4)
        agent.learn(20_000)

    :param policy: an :class:`~stable_baselines3.common.policies.ActorCriticPolicy` (alias or class)
    :param env: the new task
    :param learning_rate: SGD step size (POLICY-BASED MAML's inner step size alpha)
    :param n_steps: env steps per update
    :param gamma: discount
    :param gae_lambda: GAE's lambda for the advantages (1: Monte-Carlo returns minus the baseline)
    :param learning_starts: env steps before the first update
    :param policy_kwargs: policy arguments (the optimizer is SGD)
    :param kwargs: the other arguments of :class:`~stable_baselines3.A2C`
    """

    def __init__(self, policy: str | type[ActorCriticPolicy], env: GymEnv | str, learning_rate: float = 0.1,
                 n_steps: int = 4, gamma: float = 0.99, gae_lambda: float = 1.0, learning_starts: int = 0,
                 policy_kwargs: dict[str, Any] | None = None, **kwargs: Any) -> None:
        if n_steps < 2:
            raise ValueError(f"n_steps must be >= 2 (the advantages are normalised over a rollout), got {n_steps}")
        self.learning_starts = learning_starts
        super().__init__(policy, env, learning_rate=learning_rate, n_steps=n_steps, gamma=gamma,
                         gae_lambda=gae_lambda, ent_coef=0.0, vf_coef=0.0, max_grad_norm=float("inf"),
                         use_rms_prop=False, normalize_advantage=True, policy_kwargs={"optimizer_class": th.optim.SGD, **(policy_kwargs or {})},
                         **kwargs)

    @classmethod
    def from_meta(cls: type[SelfPolicyGradient], meta: str | Path, env: GymEnv, **kwargs: Any) -> SelfPolicyGradient:
        """The agent on ``env`` that starts from a saved :class:`~sb3_metashape.policy_maml.PolicyMAML`'s policy, with
        its inner step size, discount and GAE lambda unless ``kwargs`` give others.

        :param meta: the meta-trained model's zip
        :param env: the new task
        :param kwargs: other arguments of :class:`PolicyGradient` (``n_steps``, ``learning_starts``, ``seed``, ...)
        :raises ValueError: ``env``'s spaces are not those the policy was meta-trained on
        """
        trained = PolicyMAML.load(meta, device=kwargs.get("device", "auto"))
        settings = {"learning_rate": trained.inner_learning_rate, "gamma": trained.gamma,
                    "gae_lambda": trained.gae_lambda, **kwargs}
        policy_kwargs = {k: v for k, v in trained.policy_kwargs.items() if k not in ("optimizer_class",
                                                                                     "optimizer_kwargs")}
        agent = cls(type(trained.policy), env, policy_kwargs=policy_kwargs, **settings)
        if agent.observation_space != trained.observation_space or agent.action_space != trained.action_space:
            raise ValueError(f"{meta} was meta-trained on observations {trained.observation_space} and actions "
                             f"{trained.action_space}; this env has {agent.observation_space} and "
                             f"{agent.action_space}")
        agent.policy.load_state_dict(trained.policy.state_dict())
        return agent

    def train(self) -> None:
        if self.num_timesteps > self.learning_starts:
            super().train()
