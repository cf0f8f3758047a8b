"""``NaiveAveragingDQN``: the NAIVE AVERAGING baseline (Konidaris & Barto 2006; Snel & Whiteson 2014) as the paper
realises it: one replay buffer for all meta-training tasks and ordinary deep Q-learning, ``min_theta E_i L_i(Q_theta)``.
"""

from __future__ import annotations

from sb3_metashape.meta_dqn.maml import td_loss
from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN

__all__ = ["NaiveAveragingDQN"]


class NaiveAveragingDQN(MultiTaskDQN):
    """Multi-task MD3QN with one shared replay buffer and plain Q-learning updates.

    Same collection, network, number of updates and transitions per update as :class:`~sb3_metashape.MetaDQN`:
    each update draws ``2 * batch_size`` transitions from each env column of the shared buffer
    (``2 * meta_batch_size * batch_size`` in all, what one meta-update reads) and takes one Adam step on their mean
    TD loss by autograd, with no inner step. The shared buffer holds ``buffer_size`` rows per env of the meta-batch
    VecEnv.
    """

    shared_buffer = True

    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        """``gradient_steps`` Q-learning updates on batches of the shared buffer."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        losses = []
        for _ in range(gradient_steps):
            samples = self.replay_buffer.sample(list(self.replay_buffer.slots), 2 * batch_size)
            batch = self._td_batches(samples, 1)
            loss = td_loss(self.q_net(batch.observations[0]), batch.actions[0], batch.targets[0], self.huber)
            self._apply_gradient(loss)
            losses.append(loss.item())
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", sum(losses) / len(losses))
