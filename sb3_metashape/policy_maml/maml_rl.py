"""MAML-RL (Finn, Abbeel and Levine 2017) as pure functions of a parameter dict: the policy-gradient inner step,
the outer surrogate through it, and the TRPO step that the outer loop takes.

The network is any module that maps observations to the logits of a categorical policy
(:class:`~sb3_metashape.policy_maml.policies.PolicyLogits`); its parameters are passed explicitly, so the outer
objective can differentiate through the inner step (``torch.func.functional_call``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch as th
import torch.nn.functional as F
from sb3_contrib.common.utils import conjugate_gradient_solver, flat_grad
from torch import nn
from torch.func import functional_call, vmap

__all__ = ["PGBatch", "log_probs", "reinforce_loss", "inner_step", "adapted_params", "surrogate_loss", "categorical_kl",
           "MetaObjective", "TRPOStats", "trpo_step"]

Params = dict[str, th.Tensor]


class PGBatch(NamedTuple):
    """On-policy data of one task: observations, actions and their advantages (fixed, no gradient)."""

    observations: th.Tensor
    actions: th.Tensor  # (T,) long
    advantages: th.Tensor  # (T,)


def log_probs(logits: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """``log pi(a|s)`` of a categorical policy with these logits."""
    return F.log_softmax(logits, dim=-1).gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)


def reinforce_loss(logits: th.Tensor, actions: th.Tensor, advantages: th.Tensor) -> th.Tensor:
    """The inner loss of MAML-RL, REINFORCE with a baseline: ``-mean_t log pi(a_t|s_t) A_t``."""
    return -(log_probs(logits, actions) * advantages).mean()


def inner_step(net: nn.Module, params: Params, batch: PGBatch, alpha: float, first_order: bool = False) -> Params:
    """The inner step ``phi_i = theta - alpha grad_theta L_i^PG(theta)``: one vanilla policy-gradient step on task
    ``i``'s trajectories sampled with theta (``torch.func``, so it runs under ``vmap`` over tasks).

    :return: ``phi_i``, differentiable in ``theta`` unless ``first_order``
    """

    def loss(p: Params) -> th.Tensor:
        return reinforce_loss(functional_call(net, p, (batch.observations,)), batch.actions, batch.advantages)

    grads = th.func.grad(loss)(params)
    if first_order:
        grads = {name: g.detach() for name, g in grads.items()}
    return {name: params[name] - alpha * grads[name] for name in params}


def adapted_params(net: nn.Module, params: Params, batches: PGBatch, alpha: float) -> Params:
    """Every task's ``phi_i`` (no gradient), stacked along a leading task dim, from batches stacked the same way."""
    with th.no_grad():
        return vmap(lambda batch: inner_step(net, params, PGBatch(*batch), alpha, first_order=True),
                    randomness="same")(tuple(batches))


def surrogate_loss(logits: th.Tensor, old_log_probs: th.Tensor, actions: th.Tensor,
                   advantages: th.Tensor) -> th.Tensor:
    """TRPO's surrogate ``-mean_t pi(a_t|s_t) / pi_old(a_t|s_t) A_t`` on data sampled with ``pi_old``."""
    return -(th.exp(log_probs(logits, actions) - old_log_probs) * advantages).mean()


def categorical_kl(old_logits: th.Tensor, logits: th.Tensor) -> th.Tensor:
    """``mean_s KL(pi_old(.|s) || pi(.|s))`` of two categorical policies."""
    old = F.log_softmax(old_logits, dim=-1)
    return (old.exp() * (old - F.log_softmax(logits, dim=-1))).sum(-1).mean()


class MetaObjective:
    """The outer objective of MAML-RL, with the KL that bounds its step, for the tasks of one iteration.

    For each task ``i``: ``phi_i(theta)`` is the inner step on its pre-update batch, and its post-update batch was
    sampled with ``phi_i(theta_0)``, theta_0 being the parameters of the first call. The loss is
    ``mean_i surrogate(phi_i(theta))`` on the post-update batches (ratios to the policies that sampled them), the
    constraint ``mean_i KL(pi_{phi_i(anchor)} || pi_{phi_i(theta)})`` on their observations, with the anchor set
    by :meth:`set_anchor` (at first: theta_0). Tasks are batched with ``torch.func.vmap``.

    The parameters may hold more than the actor's (NORML's learned advantage, LIRPG-META's intrinsic reward): the
    inner step adapts the actor's only, and ``inner_advantages`` computes the inner step's advantages from all of
    them. Actor parameters missing from them are the net's own, held fixed (LIRPG-META meta-learns no policy).

    :param net: observations -> logits
    :param pre: the pre-update batches stacked over tasks (leading dim K): advantages of the inner step
    :param post: the post-update batches stacked the same way: advantages of the outer step
    :param alpha: the inner step size
    :param first_order: no gradient through the inner step
    :param inner_advantages: ``(params, one task's pre-update batch, *its inner_inputs) -> advantages`` that
        replace the batch's own in the inner step; ``None``: the batch's own
    :param inner_inputs: more data of every pre-update step that ``inner_advantages`` reads (e.g. the next
        observations), each stacked like ``pre``
    """

    def __init__(self, net: nn.Module, pre: PGBatch, post: PGBatch, alpha: float, first_order: bool = False,
                 inner_advantages: Callable[..., th.Tensor] | None = None,
                 inner_inputs: tuple[th.Tensor, ...] = ()) -> None:
        self.net, self.pre, self.post, self.alpha, self.first_order = net, pre, post, alpha, first_order
        self.inner_advantages, self.inner_inputs = inner_advantages, inner_inputs
        self.fixed_actor = {name: p.detach() for name, p in net.named_parameters()}
        self.data_logits: th.Tensor | None = None
        self.anchor_logits: th.Tensor | None = None

    def post_logits(self, params: Params) -> th.Tensor:
        """The logits of ``pi_{phi_i(params)}`` on each task's post-update observations, ``(K, T, n_actions)``."""

        def one_task(p: Params, pre: tuple[th.Tensor, ...], post_obs: th.Tensor,
                     inputs: tuple[th.Tensor, ...]) -> th.Tensor:
            batch = PGBatch(*pre)
            if self.inner_advantages is not None:
                batch = batch._replace(advantages=self.inner_advantages(p, batch, *inputs))
            actor = {name: p.get(name, fixed) for name, fixed in self.fixed_actor.items()}
            return functional_call(self.net, inner_step(self.net, actor, batch, self.alpha, self.first_order),
                                   (post_obs,))

        return vmap(one_task, in_dims=(None, 0, 0, 0), randomness="same")(
            params, tuple(self.pre), self.post.observations, self.inner_inputs)

    def set_anchor(self, params: Params) -> None:
        """Measure the KL from the adapted policies at ``params`` from now on."""
        with th.no_grad():
            self.anchor_logits = self.post_logits(params).detach()

    def __call__(self, params: Params) -> tuple[th.Tensor, th.Tensor]:
        """``(outer loss, KL)`` at ``params``."""
        logits = self.post_logits(params)
        if self.data_logits is None:
            self.data_logits = self.anchor_logits = logits.detach()
        loss = surrogate_loss(logits, log_probs(self.data_logits, self.post.actions), self.post.actions,
                              self.post.advantages)
        return loss, categorical_kl(self.anchor_logits, logits)

    def kl_to_data(self, params: Params) -> float:
        """``mean_i KL(pi_{phi_i(theta_0)} || pi_{phi_i(params)})``: how far the steps so far moved from the
        policies that sampled the data (each step's trust region bounds only its own move)."""
        assert self.data_logits is not None, "call the objective first"
        return categorical_kl(self.data_logits, self.post_logits(params)).item()


class TRPOStats(NamedTuple):
    """What one TRPO step did."""

    loss_before: float
    loss_after: float
    kl: float
    accepted: bool


def _unflat(vector: th.Tensor, like: Params) -> Params:
    out, start = {}, 0
    for name, p in like.items():
        out[name] = vector[start:start + p.numel()].view_as(p)
        start += p.numel()
    return out


def trpo_step(objective: Callable[[Params], tuple[th.Tensor, th.Tensor]], params: Params, max_kl: float,
              damping: float = 1e-5, cg_max_steps: int = 10, backtrack_ratio: float = 0.8,
              max_backtracks: int = 15) -> tuple[Params, TRPOStats]:
    """One TRPO step (Schulman et al. 2015) on ``objective``: natural-gradient direction by conjugate gradient on
    Fisher-vector products (Hessian-vector products of the KL), scaled to the trust region's boundary, then a
    backtracking line search that accepts the first point that lowers the loss and keeps ``KL <= max_kl``.

    :param objective: ``params -> (loss, KL to the anchor)``; the anchor is ``params`` (the KL is 0 there)
    :param params: the current parameters (leaf tensors that require grad)
    :param max_kl: the trust region's bound
    :param damping: added to the Fisher matrix (``F + damping I``)
    :param cg_max_steps: conjugate-gradient iterations
    :param backtrack_ratio: step shrink factor of the line search
    :param max_backtracks: line-search tries
    :return: the new parameters (``params`` themselves when no point was accepted) and the step's statistics
    """
    values = list(params.values())
    loss, kl = objective(params)
    gradient = flat_grad(loss, values, retain_graph=True)
    kl_gradient = flat_grad(kl, values, create_graph=True, retain_graph=True)

    def fisher_vector(vector: th.Tensor) -> th.Tensor:
        return flat_grad(kl_gradient @ vector, values, retain_graph=True) + damping * vector

    direction = conjugate_gradient_solver(fisher_vector, -gradient.detach(), max_iter=cg_max_steps)
    curvature = float(direction @ fisher_vector(direction))
    theta = th.nn.utils.parameters_to_vector([v.detach() for v in values])
    stats = TRPOStats(loss.item(), loss.item(), 0.0, False)
    if not math.isfinite(curvature) or curvature <= 0:
        return params, stats
    full_step = direction * math.sqrt(2 * max_kl / curvature)
    for k in range(max_backtracks):
        candidate = {n: p.clone().requires_grad_(True) for n, p in
                     _unflat(theta + backtrack_ratio**k * full_step, params).items()}
        new_loss, new_kl = objective(candidate)
        if new_kl.item() <= max_kl and new_loss.item() < loss.item():
            return ({n: p.detach() for n, p in candidate.items()},
                    TRPOStats(loss.item(), new_loss.item(), new_kl.item(), True))
    return params, stats
