"""``MetaDQN``: meta-learning the potential prior ``V_theta`` with MAML over MD3QN (the paper's Algorithm 1)."""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.torch_layers import NatureCNN
from torch import nn

from sb3_metashape.meta_dqn.analytic_maml import analytic_meta_gradient, meta_loss_analytic, supports_analytic_meta_gradient
from sb3_metashape.meta_dqn.maml import TDBatch, meta_loss_batched, meta_loss_loop, meta_loss_vmap, unstack_batches
from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN
from sb3_metashape.meta_dqn.task_batched import supports_task_batching

__all__ = ["MetaDQN"]

#: the forms of the eq. 9 meta-loss; all give the same meta-gradient
META_LOSSES = {"analytic": meta_loss_analytic, "batched": meta_loss_batched, "vmap": meta_loss_vmap,
               "loop": meta_loss_loop}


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
    :param meta_gradient: ``"analytic"`` (closed form, for ReLU MLPs), ``"batched"`` (batched matmuls and grouped
        convolutions over tasks, for the layers :func:`~sb3_metashape.meta_dqn.task_batched.supports_task_batching` covers),
        ``"vmap"`` (``torch.func.vmap`` over tasks), ``"loop"`` (one task at a time) or ``"auto"`` (the fastest on
        CPU: analytic for ReLU MLPs, batched for other covered MLPs and for ReLU MLPs on other devices, loop for
        NatureCNN, vmap otherwise); all give the same meta-gradient
    :param kwargs: the arguments of :class:`~sb3_metashape.meta_dqn.multitask_dqn.MultiTaskDQN`
    """

    def __init__(self, policy: Any, task_sampler: Any = None, inner_learning_rate: float = 0.01,
                 first_order: bool = False, meta_gradient: str = "auto", **kwargs: Any) -> None:
        if meta_gradient != "auto" and meta_gradient not in META_LOSSES:
            raise ValueError(f"meta_gradient must be 'auto' or one of {sorted(META_LOSSES)}, got {meta_gradient!r}")
        self.inner_learning_rate = inner_learning_rate
        self.first_order = first_order
        self.meta_gradient = meta_gradient
        super().__init__(policy, task_sampler, **kwargs)
        if hasattr(self, "q_net"):
            self._meta_gradient_form()  # an explicit form that does not cover the network fails now, not in learn()

    def _meta_gradient_form(self) -> str:
        """The form of the meta-gradient to use; raises ``ValueError`` for a form that does not cover the network."""
        if self.meta_gradient == "analytic" and not supports_analytic_meta_gradient(self.q_net):
            raise ValueError("meta_gradient='analytic' covers ReLU MLPs on flat observations (see "
                             f"supports_analytic_meta_gradient), not this network: {type(self.q_net).__name__} with "
                             f"{type(self.q_net.features_extractor).__name__}; use 'auto'")
        if self.meta_gradient == "batched" and not supports_task_batching(self.q_net):
            raise ValueError("meta_gradient='batched' does not cover a layer of this network (see "
                             "supports_task_batching); use 'auto'")
        if self.meta_gradient != "auto":
            return self.meta_gradient
        # measured on one CPU thread, meta-batch of 10 (benchmarks/meta_gradient_forms.py, and whole runs of
        # benchmarks/meta_overhead.py): "analytic" is the fastest for ReLU MLPs and "batched" for other MLPs; for
        # CNNs vmap is (25.8 s against 30.1 s batched for a GridMazes run), except NatureCNN on 64x64 frames, where
        # the per-task loop is (oneDNN prefers many small convolutions to one grouped one)
        if self._closed_form_gradient():  # numpy, so on the CPU; a ReLU MLP elsewhere is batched (below)
            return "analytic"
        if isinstance(self.q_net.features_extractor, NatureCNN):
            return "loop"
        has_conv = any(isinstance(module, nn.Conv2d) for module in self.q_net.modules())
        return "batched" if supports_task_batching(self.q_net) and not has_conv else "vmap"

    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        """``gradient_steps`` meta-updates of theta on the current meta-batch (eq. 8 inside eq. 9)."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        task_ids = [task.task_id for task in self._meta_batch]
        n_tasks = len(task_ids)
        params = dict(self.q_net.named_parameters())
        form = self._meta_gradient_form()
        meta_loss = META_LOSSES[form]
        outer_losses, inner_losses = [], []
        for _ in range(gradient_steps):
            # one gather for all tasks: rows of task i, then a second batch of each task for the outer loss
            batches = self._td_batches(self.replay_buffer.sample(task_ids * 2, batch_size), 2 * n_tasks)
            inner, outer = TDBatch(*(x[:n_tasks] for x in batches)), TDBatch(*(x[n_tasks:] for x in batches))
            if form == "analytic":  # the closed form gives the gradient itself: no autograd graph to go through
                outer_loss, inner_loss, grads = analytic_meta_gradient(
                    self.q_net, params, inner, outer, self.inner_learning_rate, self.first_order, self.huber)
                self._apply_gradient(grads=grads)
            else:
                if form == "loop":
                    inner, outer = unstack_batches(inner), unstack_batches(outer)  # type: ignore[assignment]
                outer_tensor, inner_tensor = meta_loss(self.q_net, params, inner, outer, self.inner_learning_rate,
                                                       self.first_order, self.huber)
                self._apply_gradient(outer_tensor)
                outer_loss, inner_loss = outer_tensor.item(), inner_tensor.item()
            outer_losses.append(outer_loss)
            inner_losses.append(inner_loss)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/inner_loss", sum(inner_losses) / len(inner_losses))
        self.logger.record("train/outer_loss", sum(outer_losses) / len(outer_losses))

    def _config(self) -> dict[str, Any]:
        return {**super()._config(), "inner_learning_rate": self.inner_learning_rate,
                "first_order": self.first_order}


