"""``VanillaMAMLDQN``: the VANILLA MAML baseline's meta-testing, plain Q-learning from theta."""

from __future__ import annotations

import numpy as np
import torch as th

from sb3_metashape.meta_dqn.maml import double_dqn_targets, td_loss
from sb3_metashape.meta_test.base import MetaTestDQN

__all__ = ["VanillaMAMLDQN"]


class VanillaMAMLDQN(MetaTestDQN):
    """VANILLA MAML meta-testing: ordinary multi-step double Q-learning on ``Q`` (eq. 7) from theta, no shaping."""

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        losses = []
        for _ in range(gradient_steps):
            samples = self._sample_batch(batch_size)
            with th.no_grad():
                target = double_dqn_targets(self.q_net(samples.next_observations),
                                            self.q_net_target(samples.next_observations), samples.rewards,
                                            samples.dones, samples.discounts)
            loss = td_loss(self.q_net(samples.observations), samples.actions, target)
            self._gradient_step(loss)
            losses.append(loss.item())
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", float(np.mean(losses)))
