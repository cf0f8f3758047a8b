"""``MQLDQN``: MQL's meta-training (Fakoor et al. 2020) with MD3QN as the RL part, as the paper's section 5.6 uses
it: multi-task Q-learning on a Q-network conditioned on a recurrent context of each task's recent history.

Each update, for every task of the meta-batch, a GRU over its ``history_length`` newest transitions
(:class:`~sb3_metashape.context.mql.HistoryEncoder`) gives ``z_i``, which conditions the task's TD loss (so the TD
loss trains the GRU too). At the end of :meth:`MQLDQN.learn` the model keeps a sample of the meta-training data and
each task's history (:attr:`MQLDQN.meta_transitions`, :attr:`MQLDQN.meta_histories`), saved with it: the data that
MQL's meta-test reweights.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy

from sb3_metashape.context.policies import HistoryCnnPolicy, HistoryMD3QNPolicy, HistoryMlpPolicy
from sb3_metashape.context.updates import ContextUpdates, conditioned_td_loss
from sb3_metashape.meta_dqn.buffers import TransitionSet
from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN

__all__ = ["MQLDQN"]


class MQLDQN(ContextUpdates, MultiTaskDQN):
    """MQL with MD3QN: multi-task Q-learning on ``Q(s, a, z)``, ``z`` a GRU over the task's recent history.

    Same collection, counts and transitions per update as :class:`~sb3_metashape.MetaDQN` (``2 * batch_size`` TD
    rows of each task per update; the histories are read from the same buffers and are not env interactions). While
    collecting, each task of the iteration acts with the ``z`` of its newest stored transitions (of an empty history,
    one row of zeros, before it has any), computed when the iteration starts.

    Example::

        from sb3_metashape.context import MQLDQN
        from sb3_metashape.tasks import CartPoles

        train, test = CartPoles().split(50, 5, seed=0)
        model = MQLDQN("MlpPolicy", train, seed=0).learn(20_000)
        model.save("mql_cartpoles")     # with its sample of the meta-training data

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"`` or a :class:`~sb3_metashape.context.policies.HistoryMD3QNPolicy`
    :param task_sampler: the meta-training tasks
    :param history_length: transitions of the recent history that give ``z``
    :param meta_sample_size: meta-training transitions kept with the model for meta-testing (spread evenly over
        the tasks that have data)
    :param kwargs: the arguments of :class:`~sb3_metashape.meta_dqn.multitask_dqn.MultiTaskDQN`; ``policy_kwargs``
        may set ``latent_dim`` (default 5) and ``encoder_net_arch`` (its last size: the GRU's units)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": HistoryMlpPolicy,
                                                              "CnnPolicy": HistoryCnnPolicy}
    policy: HistoryMD3QNPolicy

    def __init__(self, policy: Any, task_sampler: Any = None, history_length: int = 32,
                 meta_sample_size: int = 5_000, **kwargs: Any) -> None:
        if history_length < 1 or meta_sample_size < 1:
            raise ValueError(f"history_length and meta_sample_size must be >= 1, got {history_length} and "
                             f"{meta_sample_size}")
        self.history_length = history_length
        self.meta_sample_size = meta_sample_size
        #: a sample of the meta-training transitions, task ``i`` in the ``i``-th equal row block
        self.meta_transitions = TransitionSet()
        #: the ``history_length`` newest transitions of each of those tasks, blocked the same way
        self.meta_histories = TransitionSet()
        super().__init__(policy, task_sampler, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        if not isinstance(self.policy, HistoryMD3QNPolicy):
            raise TypeError(f"MQLDQN needs a HistoryMD3QNPolicy, got {type(self.policy).__name__}")

    def _start_iteration(self) -> None:
        super()._start_iteration()
        self.policy.set_task_variable(self._task_variables([task.task_id for task in self._meta_batch]))

    def _task_variables(self, task_ids: list[str]) -> th.Tensor:
        """One ``z`` per task: the GRU over its newest stored transitions, or over an empty history."""
        z = self.policy.empty_history_context(len(task_ids))
        known = [i for i, key in enumerate(task_ids) if self.replay_buffer.size(key) > 0]
        if known:
            history = self.replay_buffer.recent([task_ids[i] for i in known], self.history_length)
            z[known] = self.policy.history_context(history, len(known))
        return z.detach()

    def _context_loss(self, batch_size: int) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """MQL's multi-task TD loss: each task's ``2 * batch_size`` rows at the ``z`` of its history."""
        task_ids = [task.task_id for task in self._meta_batch]
        z = self.policy.history_context(self.replay_buffer.recent(task_ids, self.history_length), len(task_ids))
        td = conditioned_td_loss(self.policy, z.repeat_interleave(2 * batch_size, dim=0),
                                 self.replay_buffer.sample(task_ids, 2 * batch_size), self.huber)
        return td, {"loss": td}

    def learn(self, *args: Any, **kwargs: Any) -> MQLDQN:
        """:meth:`MultiTaskDQN.learn`, then keep the sample of meta-training data that MQL's meta-test reweights."""
        super().learn(*args, **kwargs)
        task_ids = [key for key in self.replay_buffer.slots if self.replay_buffer.size(key) > 0]
        if task_ids:
            per_task = max(1, self.meta_sample_size // len(task_ids))
            self.meta_transitions.store(self.replay_buffer.sample(task_ids, per_task))
            self.meta_histories.store(self.replay_buffer.recent(task_ids, self.history_length))
        return self

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "meta_transitions", "meta_histories"], variables

    def _config(self) -> dict[str, Any]:
        return {**super()._config(), "history_length": self.history_length,
                "meta_sample_size": self.meta_sample_size}
