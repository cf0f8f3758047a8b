"""Meta-testing from PEARL's theta: the new task's ``z`` inferred from its own transitions, then PEARL's own updates
(``PEARLMetaTestDQN``) or Algorithm 2 on the context-conditioned network (``PEARLAdaptiveShapingDQN``, OURS + PEARL).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_metashape.context.pearl_dqn import PEARLDQN, PEARLUpdates, sample_task_variable
from sb3_metashape.context.policies import CnnPolicy, ContextMD3QNPolicy, MlpPolicy
from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN
from sb3_metashape.meta_test.adaptive_dqn import AdaptiveShapingDQN
from sb3_metashape.meta_test.base import MetaTestDQN, TaskInference

__all__ = ["PEARLAdaptiveShapingDQN", "PEARLMetaTestDQN", "PosteriorSampling"]


class PosteriorSampling(TaskInference):
    """PEARL's posterior sampling on a new task, for a :class:`~sb3_metashape.meta_test.base.MetaTestDQN` whose
    network takes ``z``: the agent acts with a ``z`` drawn at each episode start from the posterior over
    ``context_size`` of the task's stored transitions (from ``N(0, I)`` before there are any).

    :param kl_weight: weight of PEARL's KL term where the agent trains with it (default in ``from_meta``: the meta
        model's)
    :param context_size: transitions of the context (default in ``from_meta``: the meta model's)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}
    policy: ContextMD3QNPolicy
    context_policy = ContextMD3QNPolicy

    def __init__(self, policy: Any, env: Any, kl_weight: float = 0.1, context_size: int = 64, **kwargs: Any) -> None:
        self.kl_weight = kl_weight
        self.context_size = context_size
        super().__init__(policy, env, **kwargs)  # type: ignore[call-arg]

    @classmethod
    def _defaults_from_meta(cls, meta: MultiTaskDQN) -> dict[str, Any]:
        assert isinstance(meta, PEARLDQN)
        return {**super()._defaults_from_meta(meta),  # type: ignore[misc]
                "kl_weight": meta.kl_weight, "context_size": meta.context_size}

    def infer_task_variable(self) -> th.Tensor:
        """Draw the ``z`` the agent acts with: from the posterior over a context of the task's stored transitions,
        or from ``N(0, I)`` while there are none; returns it."""
        buffer = self.replay_buffer  # type: ignore[attr-defined]
        if buffer is not None and buffer.size() > 0:
            with th.no_grad():
                z = sample_task_variable(*self.policy.posterior(self._sample_batch(self.context_size), 1))  # type: ignore[attr-defined]
        else:
            z = th.randn(1, self.policy.latent_dim, device=self.device)  # type: ignore[attr-defined]
        self.policy.set_task_variable(z)
        return z


class PEARLMetaTestDQN(PEARLUpdates, PosteriorSampling, MetaTestDQN):
    """PEARL meta-testing from a :class:`~sb3_metashape.context.PEARLDQN`'s theta on one new task.

    Posterior sampling (:class:`PosteriorSampling`) and, so that every method of the adaptation case takes the same
    updates, PEARL's own loss (:func:`~sb3_metashape.context.pearl_dqn.pearl_loss`) on the new task's data for the
    Q-network and the encoder, one gradient step per ``train_freq / gradient_steps`` env steps like the others;
    PEARL itself only infers ``z`` at meta-test.

    Example::

        agent = PEARLMetaTestDQN.from_meta("pearl_cartpoles.zip", test[0].make_env(), seed=0)
        agent.learn(10_000)

    :param policy: a :class:`~sb3_metashape.context.policies.ContextMD3QNPolicy` (``from_meta`` passes the meta
        model's)
    :param env: the new task's env
    :param kwargs: the arguments of :class:`PosteriorSampling` and :class:`~sb3_metashape.meta_test.base.MetaTestDQN`
    """

    huber = False  # MetaTestDQN's squared TD loss

    def _pearl_samples(self, batch_size: int) -> tuple[ReplayBufferSamples, ReplayBufferSamples, int]:
        """The new task's context and TD batch."""
        return self._sample_batch(self.context_size), self._sample_batch(batch_size), 1

    def _apply_gradient(self, loss: th.Tensor) -> None:
        self._gradient_step(loss)


class PEARLAdaptiveShapingDQN(PosteriorSampling, AdaptiveShapingDQN):
    """OURS + PEARL meta-testing: Algorithm 2 (eq. 10 and 11) on PEARL's context-conditioned network.

    The shaping potential of eq. 10 is ``V(s, z)`` and the A head is ``A(s, z, .)`` with the ``z`` of
    :class:`PosteriorSampling` (inferred from the new task's transitions, resampled at each episode start); eq. 10
    and 11 move the network as in :class:`~sb3_metashape.meta_test.adaptive_dqn.AdaptiveShapingDQN`, and the encoder
    only infers ``z``.

    :param kwargs: the arguments of :class:`PosteriorSampling` and ``AdaptiveShapingDQN``
    """
