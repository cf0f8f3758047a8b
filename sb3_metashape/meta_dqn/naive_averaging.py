"""``NaiveAveragingDQN``: the NAIVE AVERAGING baseline (Konidaris & Barto 2006; Snel & Whiteson 2014) as the paper
realises it: one replay buffer for all meta-training tasks and ordinary deep Q-learning, ``min_theta E_i L_i(Q_theta)``.
"""

from __future__ import annotations

from sb3_metashape.meta_dqn.analytic_maml import analytic_td_gradient
from sb3_metashape.meta_dqn.maml import td_loss
from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN

__all__ = ["NaiveAveragingDQN"]


class NaiveAveragingDQN(MultiTaskDQN):
    """Multi-task MD3QN with one shared replay buffer and plain Q-learning updates.

    Same collection, network, number of updates and transitions per update as :class:`~sb3_metashape.MetaDQN`:
    each update draws ``2 * batch_size`` transitions from each env column of the shared buffer
    (``2 * meta_batch_size * batch_size`` in all, what one meta-update reads) and takes one Adam step on their mean
    TD loss, with no inner step. The shared buffer holds ``buffer_size`` rows per env of the meta-batch VecEnv.

    The gradient comes from the same machinery as MetaDQN's: on the CPU, for the ReLU MLPs that
    :func:`~sb3_metashape.meta_dqn.analytic_maml.supports_analytic_meta_gradient` covers, the numpy closed form
    (:func:`~sb3_metashape.meta_dqn.analytic_maml.analytic_td_gradient`); autograd otherwise.
    """

    shared_buffer = True

    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        """``gradient_steps`` Q-learning updates on batches of the shared buffer."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        analytic = self._closed_form_gradient()
        params = dict(self.q_net.named_parameters())
        losses = []
        for _ in range(gradient_steps):
            batch = self._td_batches(self.replay_buffer.sample(list(self.replay_buffer.slots), 2 * batch_size), 1)
            if analytic:
                loss, grads = analytic_td_gradient(self.q_net, params, batch, self.huber)
                self._apply_gradient(grads=grads)
            else:
                loss_tensor = td_loss(self.q_net(batch.observations[0]), batch.actions[0], batch.targets[0],
                                      self.huber)
                self._apply_gradient(loss_tensor)
                loss = loss_tensor.item()
            losses.append(loss)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", sum(losses) / len(losses))
