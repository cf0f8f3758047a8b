"""``PEARLDQN``: PEARL's meta-training (Rakelly et al. 2019) with MD3QN as the RL part, as the paper's section 5.6
uses it: the multi-task (naive averaging) objective on a Q-network conditioned on a task variable ``z`` inferred
from each task's own transitions.

Each update, for every task of the meta-batch: a context of ``context_size`` of its transitions gives the posterior
``q(z | c_i)`` (:class:`~sb3_metashape.context.pearl.ContextEncoder`), a reparameterised sample ``z_i`` conditions the
task's TD loss (so the TD loss trains the encoder too, as PEARL's critic loss does), and ``kl_weight`` times the KL
of each posterior to ``N(0, I)`` keeps ``z`` an information bottleneck (:func:`pearl_loss`).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_metashape.context.pearl import kl_to_standard_normal
from sb3_metashape.context.policies import CnnPolicy, ContextMD3QNPolicy, MlpPolicy
from sb3_metashape.context.updates import ContextUpdates, conditioned_td_loss
from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN

__all__ = ["PEARLDQN", "PEARLUpdates", "pearl_loss", "sample_task_variable"]


def sample_task_variable(mean: th.Tensor, variance: th.Tensor) -> th.Tensor:
    """A reparameterised sample of ``N(mean, diag variance)``."""
    return mean + variance.sqrt() * th.randn_like(mean)


def pearl_loss(policy: ContextMD3QNPolicy, context: ReplayBufferSamples, batch: ReplayBufferSamples, n_tasks: int,
               kl_weight: float, huber: bool = False) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """PEARL's critic objective with the multi-step double-DQN TD loss of MD3QN.

    ``sum_i KL(q(z | c_i) || N(0, I)) * kl_weight + mean over all rows of the TD loss with z_i ~ q(z | c_i)``; the
    targets use the target network with the same ``z_i`` (no gradient), as PEARL's target values do.

    :param policy: the context-conditioned policy (online and target networks, encoder)
    :param context: the tasks' contexts, task ``i`` in the ``i``-th of ``n_tasks`` equal row blocks
    :param batch: the tasks' TD batches, blocked the same way
    :param n_tasks: number of tasks
    :param kl_weight: PEARL's ``kl_lambda``
    :param huber: Huber instead of the squared TD loss
    :return: ``(loss, td loss, KL summed over tasks)``
    """
    mean, variance = policy.posterior(context, n_tasks)
    z = sample_task_variable(mean, variance).repeat_interleave(len(batch.observations) // n_tasks, dim=0)
    td = conditioned_td_loss(policy, z, batch, huber)
    kl = kl_to_standard_normal(mean, variance).sum()
    return td + kl_weight * kl, td, kl


class PEARLUpdates(ContextUpdates):
    """The update of both PEARL agents (meta-training, meta-testing): :func:`pearl_loss` on the samples of
    :meth:`_pearl_samples`, logged as ``train/loss`` (the TD part) and ``train/kl``."""

    policy: ContextMD3QNPolicy
    kl_weight: float
    context_size: int

    def _pearl_samples(self, batch_size: int) -> tuple[ReplayBufferSamples, ReplayBufferSamples, int]:
        """``(contexts, TD batches, number of tasks)`` of one update."""
        raise NotImplementedError

    def _context_loss(self, batch_size: int) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        context, batch, n_tasks = self._pearl_samples(batch_size)
        loss, td, kl = pearl_loss(self.policy, context, batch, n_tasks, self.kl_weight, self.huber)
        return loss, {"loss": td, "kl": kl}


class PEARLDQN(PEARLUpdates, MultiTaskDQN):
    """PEARL with MD3QN: naive-averaging Q-learning on ``Q(s, a, z)`` with ``z`` inferred per task (section 5.6).

    Same collection, counts and transitions per update as :class:`~sb3_metashape.MetaDQN` (``2 * batch_size`` TD
    rows of each task per update; the contexts are read from the same buffers and are not env interactions). While
    collecting, each task of the iteration acts with one ``z`` drawn from its posterior over its stored transitions
    (from ``N(0, I)`` before it has any).

    Example::

        from sb3_metashape.context import PEARLDQN
        from sb3_metashape.tasks import CartPoles

        train, test = CartPoles().split(50, 5, seed=0)
        model = PEARLDQN("MlpPolicy", train, seed=0).learn(20_000)
        model.save("pearl_cartpoles")

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"`` or a :class:`~sb3_metashape.context.policies.ContextMD3QNPolicy`
    :param task_sampler: the meta-training tasks
    :param kl_weight: weight of the KL of the posteriors to ``N(0, I)`` (PEARL's ``kl_lambda``)
    :param context_size: transitions of a task that form its context
    :param kwargs: the arguments of :class:`~sb3_metashape.meta_dqn.multitask_dqn.MultiTaskDQN`; ``policy_kwargs``
        may set ``latent_dim`` (default 5) and ``encoder_net_arch``
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}
    policy: ContextMD3QNPolicy

    def __init__(self, policy: Any, task_sampler: Any = None, kl_weight: float = 0.1, context_size: int = 64,
                 **kwargs: Any) -> None:
        if kl_weight < 0 or context_size < 1:
            raise ValueError(f"kl_weight must be >= 0 and context_size >= 1, got {kl_weight} and {context_size}")
        self.kl_weight = kl_weight
        self.context_size = context_size
        super().__init__(policy, task_sampler, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        if not isinstance(self.policy, ContextMD3QNPolicy):
            raise TypeError(f"PEARLDQN needs a ContextMD3QNPolicy, got {type(self.policy).__name__}")

    def _start_iteration(self) -> None:
        super()._start_iteration()
        self.policy.set_task_variable(self._collection_task_variables())

    def _collection_task_variables(self) -> th.Tensor:
        """One ``z`` per env of the iteration: a posterior sample given its task's stored transitions, else a prior
        sample."""
        task_ids = [task.task_id for task in self._meta_batch]
        z = th.randn(len(task_ids), self.policy.latent_dim, device=self.device)
        known = [i for i, key in enumerate(task_ids) if self.replay_buffer.size(key) > 0]
        if known:
            with th.no_grad():
                context = self.replay_buffer.sample([task_ids[i] for i in known], self.context_size)
                z[known] = sample_task_variable(*self.policy.posterior(context, len(known)))
        return z

    def _pearl_samples(self, batch_size: int) -> tuple[ReplayBufferSamples, ReplayBufferSamples, int]:
        """Each task of the meta-batch: a context and ``2 * batch_size`` TD rows (what one MetaDQN update reads)."""
        task_ids = [task.task_id for task in self._meta_batch]
        return (self.replay_buffer.sample(task_ids, self.context_size),
                self.replay_buffer.sample(task_ids, 2 * batch_size), len(task_ids))

    def _config(self) -> dict[str, Any]:
        return {**super()._config(), "kl_weight": self.kl_weight, "context_size": self.context_size}
