"""``PolicyGradient``: meta-testing of POLICY-BASED MAML and NORML, their inner policy-gradient step repeated on the
new task."""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import A2C
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import GymEnv
from torch import nn

from sb3_metashape.common.saved import saved_algorithm
from sb3_metashape.policy_maml import NoRML, PolicyMAML

__all__ = ["PolicyGradient"]

SelfPolicyGradient = TypeVar("SelfPolicyGradient", bound="PolicyGradient")


class PolicyGradient(A2C):
    """Vanilla policy gradient: every ``n_steps`` env steps, one SGD step of size ``learning_rate`` on
    ``-mean_t log pi(a_t|s_t) A_t`` over those steps (REINFORCE with a baseline, the inner step of
    :class:`~sb3_metashape.policy_maml.PolicyMAML`), the advantages normalised over the steps. The baseline is the
    value head as it came (``vf_coef = 0``), as in the inner step of meta-training. With ``learned_advantage``
    (NORML) the advantages are ``A_psi(s_t, a_t, s_t+1)`` instead, not normalised, and the rewards are not read.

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
    :param learning_rate: SGD step size (the meta-trained inner step size alpha)
    :param n_steps: env steps per env per update (at least 2)
    :param gamma: discount
    :param gae_lambda: GAE's lambda for the advantages (1: Monte-Carlo returns minus the baseline)
    :param learning_starts: env steps before the first update
    :param learned_advantage: NORML's ``A_psi(s, a, s')`` (kept fixed); ``None``: advantages from the rewards
    :param policy_kwargs: policy arguments (the optimizer is SGD)
    :param kwargs: the other arguments of :class:`~stable_baselines3.A2C`
    """

    def __init__(self, policy: str | type[ActorCriticPolicy], env: GymEnv | str, learning_rate: float = 0.1,
                 n_steps: int = 4, gamma: float = 0.99, gae_lambda: float = 1.0, learning_starts: int = 0,
                 learned_advantage: nn.Module | None = None, policy_kwargs: dict[str, Any] | None = None,
                 **kwargs: Any) -> None:
        if n_steps < 2:
            raise ValueError(f"n_steps must be >= 2 (the advantages are normalised over a rollout), got {n_steps}")
        self.learning_starts = learning_starts
        self.learned_advantage = learned_advantage
        self._terminal_observations: list[dict[int, np.ndarray]] = []
        super().__init__(policy, env, learning_rate=learning_rate, n_steps=n_steps, gamma=gamma,
                         gae_lambda=gae_lambda, ent_coef=0.0, vf_coef=0.0, max_grad_norm=float("inf"),
                         use_rms_prop=False, normalize_advantage=learned_advantage is None,
                         policy_kwargs={"optimizer_class": th.optim.SGD, **(policy_kwargs or {})}, **kwargs)

    @classmethod
    def from_meta(cls: type[SelfPolicyGradient], meta: str | Path, env: GymEnv, **kwargs: Any) -> SelfPolicyGradient:
        """The agent on ``env`` that starts from a saved :class:`~sb3_metashape.policy_maml.PolicyMAML` (or
        :class:`~sb3_metashape.policy_maml.NoRML`, whose learned advantage it then uses), with its inner step size,
        discount and GAE lambda unless ``kwargs`` give others.

        :param meta: the meta-trained model's zip
        :param env: the new task
        :param kwargs: other arguments of :class:`PolicyGradient` (``n_steps``, ``learning_starts``, ``seed``, ...)
        :raises ValueError: not a PolicyMAML zip, or ``env``'s spaces are not those it was meta-trained on
        """
        algorithm = saved_algorithm(meta, [PolicyMAML, NoRML],  # not LIRPGMeta: its actor is not meta-learned
                                    "policy-gradient meta-testing starts from a meta-trained PolicyMAML or NoRML")
        trained = algorithm.load(meta, device=kwargs.get("device", "auto"))
        settings = {"learning_rate": trained.inner_learning_rate, "gamma": trained.gamma,
                    "gae_lambda": trained.gae_lambda, **kwargs}
        if isinstance(trained, NoRML):
            settings["learned_advantage"] = trained.advantage_net
        policy_kwargs = {k: v for k, v in trained.policy_kwargs.items() if k not in ("optimizer_class",
                                                                                     "optimizer_kwargs")}
        agent = cls(type(trained.policy), env, policy_kwargs=policy_kwargs, **settings)
        if agent.observation_space != trained.observation_space or agent.action_space != trained.action_space:
            raise ValueError(f"{meta} was meta-trained on observations {trained.observation_space} and actions "
                             f"{trained.action_space}; this env has {agent.observation_space} and "
                             f"{agent.action_space}")
        agent.policy.load_state_dict(trained.policy.state_dict())
        return agent

    def _update_info_buffer(self, infos: list[dict[str, Any]], dones: np.ndarray | None = None) -> None:
        super()._update_info_buffer(infos, dones)
        if self.learned_advantage is not None and dones is not None:  # called once per env step of a rollout
            self._terminal_observations.append({i: info["terminal_observation"] for i, info in enumerate(infos)
                                                if dones[i] and "terminal_observation" in info})

    def _next_observations(self) -> np.ndarray:
        """``s_t+1`` of every step in the rollout buffer: the next step's observation, the terminal one where an
        episode ended, and the env's current one after the last step."""
        observations = self.rollout_buffer.observations
        following = np.concatenate([observations[1:], np.asarray(self._last_obs)[None]], axis=0)
        for step, terminals in enumerate(self._terminal_observations[-len(observations):]):
            for env_index, terminal in terminals.items():
                following[step, env_index] = terminal
        self._terminal_observations.clear()
        return following

    def train(self) -> None:
        if self.learned_advantage is not None:  # NORML: A_psi(s, a, s') in place of the rewards' advantages
            buffer = self.rollout_buffer
            with th.no_grad():
                advantages = self.learned_advantage(th.as_tensor(buffer.observations, device=self.device),
                                                    th.as_tensor(buffer.actions[..., 0], device=self.device),
                                                    th.as_tensor(self._next_observations(), device=self.device))
            buffer.advantages = advantages.cpu().numpy().astype(np.float32)
        if self.num_timesteps > self.learning_starts:
            super().train()
