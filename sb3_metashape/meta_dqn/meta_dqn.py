"""``MetaDQN``: meta-learning the potential prior ``V_theta`` with MAML over MD3QN (the paper's Algorithm 1)."""

from __future__ import annotations

from typing import Any

from sb3_metashape.meta_dqn.maml import TDBatch, meta_loss_loop, meta_loss_vmap, unstack_batches
from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN

__all__ = ["MetaDQN"]

#: the forms of the eq. 9 meta-loss, which give the same meta-gradient: the fast form for any network, and the
#: per-task reference
META_LOSSES = {"vmap": meta_loss_vmap, "loop": meta_loss_loop}


class MetaDQN(MultiTaskDQN):
    """Algorithm 1: each iteration samples ``meta_batch_size`` tasks, collects epsilon-greedy data with ``Q_theta``
    into one replay buffer per task, and takes ``gradient_steps`` meta-updates: the inner step of eq. 8
    ``phi_i = theta - alpha grad L_i(theta)`` on one batch of ``D_i`` and the outer step of eq. 9 on
    ``mean_i L_i(phi_i(theta))`` on a second batch of ``D_i``, with Adam (step size ``learning_rate``, the paper's
    beta), differentiating through the inner step.

    Replay buffers persist across iterations: a task drawn again reuses its old data (off-policy reuse, which the
    paper notes DQN allows). TD targets are fixed per batch: multi-step double-DQN targets from the target network
    at ``theta``'s greedy action.

    .. code-block:: python

        from sb3_metashape import MetaDQN
        from sb3_metashape.tasks import CartPoles

        train, test = CartPoles().split(100, 10, seed=0)
        model = MetaDQN("MlpPolicy", train, seed=0).learn(50_000)
        model.save_prior("cartpoles_prior.pt")

    :param inner_learning_rate: step size alpha of the inner step (eq. 8)
    :param first_order: first-order MAML (no gradient through the inner step)
    :param meta_gradient: ``"vmap"`` (``torch.func.vmap`` over the tasks, for any network) or ``"loop"`` (one task at
        a time, the reference); both give the same meta-gradient
    :param kwargs: the arguments of :class:`~sb3_metashape.meta_dqn.multitask_dqn.MultiTaskDQN`
    """

    def __init__(self, policy: Any, task_sampler: Any = None, inner_learning_rate: float = 0.01,
                 first_order: bool = False, meta_gradient: str = "vmap", **kwargs: Any) -> None:
        self.inner_learning_rate = inner_learning_rate
        self.first_order = first_order
        self.meta_gradient = meta_gradient
        super().__init__(policy, task_sampler, **kwargs)

    def _setup_model(self) -> None:  # on construction and on ``load``
        if self.meta_gradient not in META_LOSSES:
            raise ValueError(f"meta_gradient must be one of {sorted(META_LOSSES)}, got {self.meta_gradient!r}")
        super()._setup_model()

    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        """``gradient_steps`` meta-updates of theta on the current meta-batch (eq. 8 inside eq. 9)."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        task_ids = [task.task_id for task in self._meta_batch]
        n_tasks = len(task_ids)
        params = dict(self.q_net.named_parameters())
        meta_loss = META_LOSSES[self.meta_gradient]
        outer_losses, inner_losses = [], []
        for _ in range(gradient_steps):
            # one gather for all tasks: rows of task i, then a second batch of each task for the outer loss
            batches = self._td_batches(self.replay_buffer.sample(task_ids * 2, batch_size), 2 * n_tasks)
            inner, outer = TDBatch(*(x[:n_tasks] for x in batches)), TDBatch(*(x[n_tasks:] for x in batches))
            if self.meta_gradient == "loop":
                inner, outer = unstack_batches(inner), unstack_batches(outer)  # type: ignore[assignment]
            outer_loss, inner_loss = meta_loss(self.q_net, params, inner, outer, self.inner_learning_rate,
                                               self.first_order, self.huber)
            self._apply_gradient(outer_loss)
            outer_losses.append(outer_loss.item())
            inner_losses.append(inner_loss.item())
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/inner_loss", sum(inner_losses) / len(inner_losses))
        self.logger.record("train/outer_loss", sum(outer_losses) / len(outer_losses))

    def _config(self) -> dict[str, Any]:
        return {**super()._config(), "inner_learning_rate": self.inner_learning_rate,
                "first_order": self.first_order}


