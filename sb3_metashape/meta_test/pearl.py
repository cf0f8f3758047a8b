"""``PEARLMetaTestDQN``: PEARL's meta-testing with MD3QN: infer the new task's ``z`` from its own transitions."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_metashape.context.pearl_dqn import PEARLDQN, PEARLUpdates, sample_task_variable
from sb3_metashape.context.policies import CnnPolicy, ContextMD3QNPolicy, MlpPolicy
from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN
from sb3_metashape.meta_test.base import MetaTestDQN

__all__ = ["PEARLMetaTestDQN"]


class PEARLMetaTestDQN(PEARLUpdates, MetaTestDQN):
    """PEARL meta-testing from a :class:`~sb3_metashape.context.PEARLDQN`'s theta on one new task.

    The agent acts with a ``z`` drawn at each episode start from the posterior over ``context_size`` of the task's
    stored transitions (from ``N(0, I)`` before there are any), as PEARL's posterior sampling does. So that every
    method of the adaptation case takes the same updates, it also keeps training the Q-network and the encoder on the
    new task with PEARL's own loss (:func:`~sb3_metashape.context.pearl_dqn.pearl_loss`), one gradient step per
    ``train_freq / gradient_steps`` env steps like the others; PEARL itself only infers ``z`` at meta-test.

    Example::

        agent = PEARLMetaTestDQN.from_meta("pearl_cartpoles.zip", test[0].make_env(), seed=0)
        agent.learn(10_000)

    :param policy: a :class:`~sb3_metashape.context.policies.ContextMD3QNPolicy` (``from_meta`` passes the meta
        model's)
    :param env: the new task's env
    :param kl_weight: weight of the KL term (default in ``from_meta``: the meta model's)
    :param context_size: transitions of the context (default in ``from_meta``: the meta model's)
    :param kwargs: the arguments of :class:`~sb3_metashape.meta_test.base.MetaTestDQN`
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}
    policy: ContextMD3QNPolicy
    reads_context = True
    huber = False  # MetaTestDQN's squared TD loss

    def __init__(self, policy: Any, env: Any, kl_weight: float = 0.1, context_size: int = 64, **kwargs: Any) -> None:
        self.kl_weight = kl_weight
        self.context_size = context_size
        super().__init__(policy, env, **kwargs)

    @classmethod
    def _defaults_from_meta(cls, meta: MultiTaskDQN) -> dict[str, Any]:
        assert isinstance(meta, PEARLDQN)
        return {**super()._defaults_from_meta(meta), "kl_weight": meta.kl_weight, "context_size": meta.context_size}

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        result = super()._setup_learn(*args, **kwargs)
        self.infer_task_variable()
        return result

    def infer_task_variable(self) -> th.Tensor:
        """Draw the ``z`` the agent acts with: from the posterior over a context of the task's stored transitions,
        or from ``N(0, I)`` while there are none; returns it."""
        if self.replay_buffer is not None and self.replay_buffer.size() > 0:
            with th.no_grad():
                z = sample_task_variable(*self.policy.posterior(self._sample_batch(self.context_size), 1))
        else:
            z = th.randn(1, self.policy.latent_dim, device=self.device)
        self.policy.set_task_variable(z)
        return z

    def _on_step(self) -> None:
        super()._on_step()
        if np.any(self._last_episode_starts):  # an episode just ended: a new posterior sample for the next one
            self.infer_task_variable()

    def _pearl_samples(self, batch_size: int) -> tuple[ReplayBufferSamples, ReplayBufferSamples, int]:
        """The new task's context and TD batch."""
        return self._sample_batch(self.context_size), self._sample_batch(batch_size), 1

    def _apply_gradient(self, loss: th.Tensor) -> None:
        self._gradient_step(loss)
