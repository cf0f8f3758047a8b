"""What the context-conditioned agents (PEARL's, MQL's) share: the multi-step double-DQN TD loss at given task
variables, and the update loop around a loss."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_metashape.context.policies import TaskConditionedMD3QNPolicy
from sb3_metashape.meta_dqn.maml import double_dqn_targets, td_loss

__all__ = ["ContextUpdates", "conditioned_td_loss"]


def conditioned_td_loss(policy: TaskConditionedMD3QNPolicy, z: th.Tensor, batch: ReplayBufferSamples,
                        huber: bool = False, weights: th.Tensor | None = None) -> th.Tensor:
    """MD3QN's TD loss with the task variable ``z`` of each row; the targets use the target network at the same
    ``z``, without gradient.

    :param z: one row per row of ``batch``
    :param weights: per-row weights of the mean (MQL's propensity weights)
    """
    with th.no_grad():
        targets = double_dqn_targets(policy.q_net(batch.next_observations, z),
                                     policy.q_net_target(batch.next_observations, z),
                                     batch.rewards.flatten(), batch.dones.flatten(), batch.discounts.flatten())
    return td_loss(policy.q_net(batch.observations, z), batch.actions.flatten().long(), targets, huber, weights)


class ContextUpdates:
    """Gradient steps of :meth:`_context_loss`, whose named parts are logged as ``train/<name>`` (``train/loss``:
    the TD part)."""

    policy: TaskConditionedMD3QNPolicy
    huber: bool

    def _context_loss(self, batch_size: int) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """``(loss to minimise, its parts to log)`` of one update."""
        raise NotImplementedError

    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        """``gradient_steps`` updates of :meth:`_context_loss`."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)  # type: ignore[attr-defined]
        logged: dict[str, list[float]] = defaultdict(list)
        for _ in range(gradient_steps):
            loss, parts = self._context_loss(batch_size)
            self._apply_gradient(loss)  # type: ignore[attr-defined]
            for name, value in parts.items():
                logged[name].append(float(value.detach()))
        self._n_updates += gradient_steps  # type: ignore[attr-defined]
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")  # type: ignore[attr-defined]
        for name, values in logged.items():
            self.logger.record(f"train/{name}", float(np.mean(values)))  # type: ignore[attr-defined]
