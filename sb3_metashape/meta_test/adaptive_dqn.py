"""``AdaptiveShapingDQN``: meta-testing by adaptation with the advantage head (the paper's Algorithm 2, eq. 10/11)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples

from sb3_metashape.meta_dqn.maml import double_dqn_targets, td_loss
from sb3_metashape.meta_dqn.policies import MD3QNPolicy
from sb3_metashape.meta_test.base import MetaTestDQN

__all__ = ["AdaptiveShapingDQN", "VALUE_UPDATES", "shaped_n_step_reward"]

#: what eq. 11 may move: the whole network (eq. 11 as written) or the V head only
VALUE_UPDATES = ("network", "value_head")


def shaped_n_step_reward(n_step_reward: th.Tensor, value: th.Tensor, next_value: th.Tensor, dones: th.Tensor,
                         discounts: th.Tensor) -> th.Tensor:
    """The n-step shaped return ``R'_n = R_n + gamma^m (1 - done) V(s_m) - V(s_0)``.

    Shaping telescopes over the window: ``sum_k gamma^k (r_k + gamma V(s_{k+1}) - V(s_k))`` leaves only the two
    ends, with ``V(s_m) = 0`` at a true termination (``m`` = the window's length, ``discounts = gamma^m``).
    """
    return n_step_reward + discounts * (1.0 - dones) * next_value - value


class AdaptiveShapingDQN(MetaTestDQN):
    """Algorithm 2, adaptation with the advantage head: each gradient step alternates

    * eq. 10: the A head learns the *shaped* task, ``|| R' + gamma^m max_a' A(s_m, a') - A(s, a) ||^2`` with
      ``R' = R + gamma V(s') - V(s)`` from the *current* V head (:func:`shaped_n_step_reward`; the replay buffer
      stores raw rewards and shapes at sampling time);
    * eq. 11: the V head moves toward ``y = max_a A(s, a) + V(s)``, ``y`` held fixed.

    ``V(s_m) = 0`` and ``A(s_m, .) = 0`` where the window ends in a termination. ``max A(s_m, .)`` is read from the
    target network at the online network's argmax (double DQN). ``R'`` and ``y`` carry no gradient. Data are
    collected epsilon-greedy on ``A`` (``argmax A = argmax Q``).

    .. code-block:: python

        model = AdaptiveShapingDQN.from_meta("meta_dqn.zip", task.make_env(), seed=0)
        model.learn(10_000)

    :param potential_noise: if set, replace ``V`` in ``R'`` by Gaussian noise of this scale (the RANDOM NOISE
        SHAPING ablation of section 5.2); ``None`` (default) is Algorithm 2
    :param value_update: what eq. 11 moves: ``"network"`` (default, eq. 11 as written: every parameter of
        ``phi_j``, the trunk that the A head shares included) or ``"value_head"`` (the V head's own weights only, so
        the trunk learns from eq. 10 alone; dueling networks only). docs/meta_testing.md says what each does.
    :param kwargs: the arguments of SB3's ``DQN``
    :raises ValueError: an unknown ``value_update``, or ``"value_head"`` on a network without a V head (MDDQN)
    """

    def __init__(self, policy: str | type[MD3QNPolicy], env: GymEnv | str | None,
                 potential_noise: float | None = None, value_update: str = "network", **kwargs: Any) -> None:
        if value_update not in VALUE_UPDATES:
            raise ValueError(f"value_update must be one of {VALUE_UPDATES}, got {value_update!r}")
        self.potential_noise = potential_noise
        self.value_update = value_update
        super().__init__(policy, env, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        if self.value_update == "value_head" and not self.q_net.dueling:
            raise ValueError("value_update='value_head' needs a dueling network (a V head); this one has none")

    def shaping_potentials(self, samples: ReplayBufferSamples, value: th.Tensor,
                           next_value: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The potentials ``(Phi(s_0), Phi(s_m))`` that shape a batch: the current V head's ``value = V(s_0)`` and
        ``next_value = V(s_m)`` (no gradient), or Gaussian noise of scale ``potential_noise`` in their place (RANDOM
        NOISE SHAPING)."""
        if self.potential_noise is not None:
            return th.randn_like(value) * self.potential_noise, th.randn_like(next_value) * self.potential_noise
        return value, next_value

    def advantage_loss(self, samples: ReplayBufferSamples) -> th.Tensor:
        """Eq. 10 on a batch: TD loss of the A head on the shaped reward of the current V head (one forward pass of
        the online network at ``s_0`` and at ``s_m``, of the target network at ``s_m``)."""
        value, advantage = self.q_net.value_and_advantage(samples.observations)
        with th.no_grad():
            next_value, next_adv_online = self.q_net.value_and_advantage(samples.next_observations)
            _, next_adv_target = self.q_net_target.value_and_advantage(samples.next_observations)
            potential, next_potential = self.shaping_potentials(samples, value.detach(), next_value)
            shaped = shaped_n_step_reward(samples.rewards, potential, next_potential, samples.dones, samples.discounts)
            target = double_dqn_targets(next_adv_online, next_adv_target, shaped, samples.dones, samples.discounts)
        return td_loss(advantage, samples.actions, target, huber=False)

    def value_loss(self, samples: ReplayBufferSamples) -> th.Tensor:
        """Eq. 11 on a batch: ``|| V(s) - y ||^2`` with ``y = max_a A(s, a) + V(s)`` held fixed; with
        ``value_update="value_head"`` its gradient reaches the V head's weights only."""
        if self.value_update == "network":
            value, advantage = self.q_net.value_and_advantage(samples.observations)
        else:
            q_net = self.q_net
            with th.no_grad():
                latent = q_net.latent(samples.observations)
                advantage = q_net.advantage_head(latent)
            value = q_net.value_head(latent).squeeze(-1)
        y = (advantage.max(dim=-1).values + value).detach()
        return F.mse_loss(value, y)

    def adaptation_step(self, samples: ReplayBufferSamples) -> tuple[float, float]:
        """One gradient step of Algorithm 2 on a batch: eq. 10, then eq. 11 on the updated network; the two losses."""
        a_loss = self.advantage_loss(samples)
        self._gradient_step(a_loss)
        v_loss = self.value_loss(samples)
        self._gradient_step(v_loss)
        return a_loss.item(), v_loss.item()

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        a_losses, v_losses = [], []
        for _ in range(gradient_steps):
            a_loss, v_loss = self.adaptation_step(self._sample_batch(batch_size))
            a_losses.append(a_loss)
            v_losses.append(v_loss)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/advantage_loss", float(np.mean(a_losses)))
        self.logger.record("train/value_loss", float(np.mean(v_losses)))
