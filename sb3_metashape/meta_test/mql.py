"""Meta-testing from MQL's theta: the new task's ``z`` from the GRU over its recent history, then MQL's adaptation
(``MQLMetaTestDQN``: the new task's data plus propensity-reweighted meta-training data, with a proximal term) or
Algorithm 2 on the context-conditioned network (``MQLAdaptiveShapingDQN``, OURS + MQL)."""

from __future__ import annotations

import copy
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from torch import nn

from sb3_metashape.context.mql import PropensityClassifier, effective_sample_size
from sb3_metashape.context.mql_dqn import MQLDQN
from sb3_metashape.context.policies import HistoryCnnPolicy, HistoryMD3QNPolicy, HistoryMlpPolicy
from sb3_metashape.context.updates import ContextUpdates, conditioned_td_loss
from sb3_metashape.meta_dqn.buffers import TransitionSet, recent_rows
from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN
from sb3_metashape.meta_test.adaptive_dqn import AdaptiveShapingDQN
from sb3_metashape.meta_test.base import MetaTestDQN, TaskInference

__all__ = ["MQLAdaptiveShapingDQN", "MQLMetaTestDQN", "RecentHistory", "proximal_term"]


def proximal_term(parameters: list[th.Tensor], anchor: list[th.Tensor]) -> th.Tensor:
    """``||theta - theta_meta||^2`` over matching parameter lists (MQL's proximal term, before its weight)."""
    return th.stack([(p - a.detach()).square().sum() for p, a in zip(parameters, anchor)]).sum()


class RecentHistory(TaskInference):
    """MQL's context on a new task, for a :class:`~sb3_metashape.meta_test.base.MetaTestDQN` whose network takes
    ``z``: the GRU over the task's ``history_length`` newest stored transitions (an empty history before there are
    any), recomputed whenever an episode ends.

    :param history_length: transitions of the history (default in ``from_meta``: the meta model's)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": HistoryMlpPolicy,
                                                              "CnnPolicy": HistoryCnnPolicy}
    policy: HistoryMD3QNPolicy
    context_policy = HistoryMD3QNPolicy

    def __init__(self, policy: Any, env: Any, history_length: int = 32, **kwargs: Any) -> None:
        self.history_length = history_length
        super().__init__(policy, env, **kwargs)  # type: ignore[call-arg]

    @classmethod
    def _defaults_from_meta(cls, meta: MultiTaskDQN) -> dict[str, Any]:
        assert isinstance(meta, MQLDQN)
        return {**super()._defaults_from_meta(meta), "history_length": meta.history_length}  # type: ignore[misc]

    def recent_history(self) -> ReplayBufferSamples:
        """The task's ``history_length`` newest stored transitions, oldest first."""
        buffer = self.replay_buffer  # type: ignore[attr-defined]
        rows = recent_rows(buffer.pos, buffer.full, self.history_length, buffer.buffer_size)
        return self._as_batch(buffer._get_samples(rows))  # type: ignore[attr-defined]

    def infer_task_variable(self) -> th.Tensor:
        """Set the ``z`` of the task's recent history (of an empty one while there is none); return it."""
        buffer = self.replay_buffer  # type: ignore[attr-defined]
        with th.no_grad():
            if buffer is not None and buffer.size() > 0:
                z = self.policy.history_context(self.recent_history(), 1)
            else:
                z = self.policy.empty_history_context()
        self.policy.set_task_variable(z)
        return z


class MQLMetaTestDQN(ContextUpdates, RecentHistory, MetaTestDQN):
    """MQL meta-testing from a :class:`~sb3_metashape.context.MQLDQN`'s theta on one new task (Fakoor et al. 2020).

    Each update minimises ``L_new(theta) + E_meta[beta L(theta)] + (1 - ESS) / 2 * ||theta - theta_meta||^2``: the
    TD loss on the new task's data at the ``z`` of its recent history (:class:`RecentHistory`), the TD loss on the meta-training sample
    saved with the meta model, each row at its own task's ``z`` and weighted by ``beta``, the propensity-score
    estimate of ``p_new / p_meta`` (a logistic classifier between the two data sets' transitions, clipped at
    ``max_density_ratio``), and MQL's proximal term, whose weight is one minus the normalised effective sample size
    of the weights. The classifier, and the meta-training tasks' ``z`` (from their saved histories, without
    gradient), are refitted every ``propensity_interval`` new env steps. One gradient step per
    ``train_freq / gradient_steps`` env steps like the other agents; ``theta`` is the Q-network and the GRU (which
    the new task's TD loss trains through its ``z``).

    Example::

        agent = MQLMetaTestDQN.from_meta("mql_cartpoles.zip", test[0].make_env(), seed=0)
        agent.learn(10_000)

    :param meta_transitions: the meta model's sample of meta-training transitions (``from_meta`` passes it)
    :param meta_histories: each of its tasks' history, blocked the same way (``from_meta`` passes it)
    :param propensity_interval: new env steps between fits of the propensity classifier
    :param max_density_ratio: clip of the weights ``beta``
    :param kwargs: the arguments of :class:`RecentHistory` and :class:`~sb3_metashape.meta_test.base.MetaTestDQN`
    """

    huber = False  # MetaTestDQN's squared TD loss

    def __init__(self, policy: Any, env: Any, meta_transitions: ReplayBufferSamples | None = None,
                 meta_histories: ReplayBufferSamples | None = None, propensity_interval: int = 1_000,
                 max_density_ratio: float = 10.0, **kwargs: Any) -> None:
        if propensity_interval < 1 or max_density_ratio <= 0:
            raise ValueError(f"propensity_interval must be >= 1 and max_density_ratio > 0, got "
                             f"{propensity_interval} and {max_density_ratio}")
        self.meta_transitions = TransitionSet()
        self.meta_histories = TransitionSet()
        if meta_transitions is not None and meta_histories is not None:
            self.meta_transitions.store(meta_transitions)
            self.meta_histories.store(meta_histories)
        self.propensity_interval = propensity_interval
        self.max_density_ratio = max_density_ratio
        self.meta_weights: th.Tensor | None = None
        self.meta_task_variables: th.Tensor | None = None
        self.proximal_weight = 0.0
        self._fitted_at = -propensity_interval
        super().__init__(policy, env, **kwargs)

    @classmethod
    def _defaults_from_meta(cls, meta: MultiTaskDQN) -> dict[str, Any]:
        assert isinstance(meta, MQLDQN)
        if len(meta.meta_transitions) == 0:
            raise ValueError("the MQL model keeps no meta-training data: meta-train it with learn() first")
        return {**super()._defaults_from_meta(meta), "meta_transitions": meta.meta_transitions.samples(),
                "meta_histories": meta.meta_histories.samples()}

    @classmethod
    def from_meta(cls, meta: Any, env: Any, **kwargs: Any) -> MQLMetaTestDQN:
        model = super().from_meta(meta, env, **kwargs)
        model.anchor.load_state_dict(model._adapted().state_dict())  # theta_meta of the proximal term
        return model

    def _setup_model(self) -> None:
        super()._setup_model()
        self.anchor = copy.deepcopy(self._adapted()).requires_grad_(False)

    def _adapted(self) -> nn.ModuleDict:
        """What the updates move: the online Q-network and the GRU."""
        return nn.ModuleDict({"q_net": self.policy.q_net, "encoder": self.policy.encoder})

    def fit_propensity(self) -> th.Tensor:
        """Refit the classifier between the meta-training sample and as many of the new task's transitions (all,
        if fewer); set the weights ``beta`` of the sample, the proximal weight ``1 - ESS`` and the ``z`` of each
        meta-training task (from its saved history, at the current parameters); return ``beta``."""
        n_meta = len(self.meta_transitions)
        with th.no_grad():
            n_tasks = len(self.meta_histories) // self.history_length
            self.meta_task_variables = self.policy.history_context(self._as_batch(self.meta_histories.samples()),
                                                                   n_tasks)
            meta_rows = self.policy.context_transitions(self.meta_transitions.samples())
            new_rows = self.policy.context_transitions(self._sample_batch(min(n_meta, self.replay_buffer.size())))
        classifier = PropensityClassifier(meta_rows.shape[-1]).to(self.device).fit(meta_rows, new_rows)
        self.meta_weights = classifier.density_ratio(meta_rows).clamp(max=self.max_density_ratio)
        self.proximal_weight = float(1.0 - effective_sample_size(self.meta_weights))
        self._fitted_at = self.num_timesteps
        return self.meta_weights

    def _context_loss(self, batch_size: int) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        if len(self.meta_transitions) == 0:
            raise ValueError("MQLMetaTestDQN needs the meta-training sample: build it with from_meta")
        if self.meta_weights is None or self.num_timesteps - self._fitted_at >= self.propensity_interval:
            self.fit_propensity()
        assert self.meta_weights is not None and self.meta_task_variables is not None
        z_new = self.policy.history_context(self.recent_history(), 1).expand(batch_size, -1)
        td_new = conditioned_td_loss(self.policy, z_new, self._sample_batch(batch_size), self.huber)
        rows = th.as_tensor(np.random.randint(len(self.meta_transitions), size=batch_size), device=self.device)
        z_rows = self.meta_task_variables[rows // (len(self.meta_transitions) // len(self.meta_task_variables))]
        td_meta = conditioned_td_loss(self.policy, z_rows, self._as_batch(self.meta_transitions.samples(rows)),
                                      self.huber, self.meta_weights[rows])
        proximal = proximal_term(list(self._adapted().parameters()), list(self.anchor.parameters()))
        loss = td_new + td_meta + 0.5 * self.proximal_weight * proximal
        return loss, {"loss": td_new, "meta_loss": td_meta, "proximal": proximal,
                      "proximal_weight": th.tensor(self.proximal_weight)}

    def _apply_gradient(self, loss: th.Tensor) -> None:
        self._gradient_step(loss)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "meta_transitions", "meta_histories", "anchor"], variables

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "meta_weights", "meta_task_variables"]


class MQLAdaptiveShapingDQN(RecentHistory, AdaptiveShapingDQN):
    """OURS + MQL meta-testing: Algorithm 2 (eq. 10 and 11) on MQL's context-conditioned network.

    The shaping potential of eq. 10 is ``V(s, z)`` and the A head is ``A(s, z, .)`` with the ``z`` of
    :class:`RecentHistory` (the GRU over the new task's recent history); eq. 10 and 11 move the network as in
    :class:`~sb3_metashape.meta_test.adaptive_dqn.AdaptiveShapingDQN`, and the GRU only infers ``z``.

    :param kwargs: the arguments of :class:`RecentHistory` and ``AdaptiveShapingDQN``
    """
