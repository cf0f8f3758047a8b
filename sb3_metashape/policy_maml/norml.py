"""``NoRML``: the NORML baseline (Yang et al. 2019, "NoRML: No-Reward Meta Learning"): POLICY-BASED MAML whose inner
step reads a learned advantage instead of the task's rewards."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.buffers import RolloutBuffer
from torch.func import functional_call

from sb3_metashape.policy_maml.maml_rl import PGBatch
from sb3_metashape.policy_maml.policies import TransitionMLP
from sb3_metashape.policy_maml.policy_maml import PolicyMAML

__all__ = ["NoRML"]

ADVANTAGE = "advantage."  # prefix of the learned advantage's parameters among the meta-parameters


class NoRML(PolicyMAML):
    """NORML: :class:`~sb3_metashape.policy_maml.PolicyMAML` whose inner step
    ``phi_i = theta - alpha grad_theta (-mean_t log pi(a_t|s_t) A_psi(s_t, a_t, s_t+1))`` uses a learned advantage
    and no rewards; ``psi`` is meta-learned with theta by the same TRPO steps on the post-update surrogate (whose
    advantages come from the task's rewards). Meta-testing then adapts without rewards
    (:class:`~sb3_metashape.meta_test.PolicyGradient` with ``learned_advantage``). The paper's learned offset of the
    inner step is left out.

    .. code-block:: python

        from sb3_metashape.policy_maml import NoRML
        from sb3_metashape.tasks import CartPoles

        train, test = CartPoles().split(50, 5, seed=0)
        model = NoRML("MlpPolicy", train, seed=0).learn(20_000)

    :param advantage_net_arch: hidden layer sizes of ``A_psi`` (a :class:`~sb3_metashape.policy_maml.TransitionMLP`)
    :param kwargs: the arguments of :class:`~sb3_metashape.policy_maml.PolicyMAML` (``first_order`` would cut
        ``psi``'s only path to the objective, so it is refused)
    """

    learned_module: ClassVar[str | None] = "advantage_net"

    def __init__(self, policy: Any, task_sampler: Any = None, advantage_net_arch: tuple[int, ...] = (64, 64),
                 **kwargs: Any) -> None:
        self.advantage_net_arch = tuple(advantage_net_arch)
        super().__init__(policy, task_sampler, **kwargs)

    def _setup_model(self) -> None:  # on construction and on ``load``
        super()._setup_model()
        self.advantage_net = TransitionMLP(self.observation_space, int(self.action_space.n), self.advantage_net_arch,
                                           self.policy.normalize_images).to(self.device)

    def _inner_inputs(self, buffer: RolloutBuffer, next_observations: th.Tensor) -> tuple[th.Tensor, ...]:
        return (next_observations,)

    def inner_advantages(self, params: dict[str, th.Tensor], batch: PGBatch, *inputs: th.Tensor) -> th.Tensor:
        """``A_psi(s, a, s')`` on one task's batch, ``psi`` read from ``params`` (the meta-parameters)."""
        psi = {name[len(ADVANTAGE):]: p for name, p in params.items() if name.startswith(ADVANTAGE)}
        return functional_call(self.advantage_net, psi, (batch.observations, batch.actions, inputs[0]))

    def _meta_parameters(self) -> dict[str, th.nn.Parameter]:
        """The actor's parameters and the learned advantage's (prefixed ``advantage.``)."""
        return {**super()._meta_parameters(),
                **{ADVANTAGE + name: p for name, p in self.advantage_net.named_parameters()}}
