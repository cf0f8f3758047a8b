"""MAML over TD losses (the paper's eq. 8 and eq. 9) as pure functions of a parameter dict.

Two forms compute the same meta-gradient: :func:`meta_loss_loop`, one task at a time, the readable reference (and
the tests' oracle), and :func:`meta_loss_vmap`, ``torch.func.vmap`` over tasks, the fast form for any network. Both
differentiate through the inner step unless ``first_order``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch as th
import torch.nn.functional as F
from torch import nn
from torch.func import functional_call, grad_and_value, vmap

__all__ = ["TDBatch", "double_dqn_targets", "td_loss", "inner_step", "meta_loss_loop", "meta_loss_vmap",
           "stack_batches", "unstack_batches"]

Params = dict[str, th.Tensor]


class TDBatch(NamedTuple):
    """Observations, actions and fixed (no-gradient) TD targets of one task's batch."""

    observations: th.Tensor
    actions: th.Tensor  # (B,) long
    targets: th.Tensor  # (B,)


def double_dqn_targets(
    next_q_online: th.Tensor, next_q_target: th.Tensor, rewards: th.Tensor, dones: th.Tensor, discounts: th.Tensor
) -> th.Tensor:
    """Multi-step double-DQN target ``y = R_n + gamma^n (1 - done) Q_target(s_n, argmax_a Q_online(s_n, a))``.

    :param next_q_online: online-network Q-values at the n-th next state, ``(B, n_actions)``
    :param next_q_target: target-network Q-values at the same states, ``(B, n_actions)``
    :param rewards: discounted n-step reward sums ``R_n``, ``(B,)``
    :param dones: 1 where the n-step window ends in a true termination, ``(B,)``
    :param discounts: ``gamma^k`` with ``k`` the window's length (SB3's ``NStepReplayBuffer``), ``(B,)``
    """
    greedy = next_q_online.argmax(dim=-1, keepdim=True)
    return rewards + discounts * (1.0 - dones) * next_q_target.gather(-1, greedy).squeeze(-1)


def td_loss(q_values: th.Tensor, actions: th.Tensor, targets: th.Tensor, huber: bool = False,
            weights: th.Tensor | None = None) -> th.Tensor:
    """The Q-learning loss ``L^Q = E ||y - Q(s, a)||^2`` (squared as in the paper, or Huber).

    :param weights: per-row weights of the mean (MQL's propensity weights), none by default
    """
    chosen = q_values.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
    errors = F.smooth_l1_loss(chosen, targets, reduction="none") if huber else (chosen - targets).square()
    return errors.mean() if weights is None else (weights * errors).mean()


def _batch_loss(q_net: nn.Module, params: Params, batch: TDBatch, huber: bool) -> th.Tensor:
    return td_loss(functional_call(q_net, params, (batch.observations,)), batch.actions, batch.targets, huber)


def inner_step(q_net: nn.Module, params: Params, batch: TDBatch, alpha: float, first_order: bool = False,
               huber: bool = False) -> tuple[Params, th.Tensor]:
    """Eq. 8: ``phi_i = theta - alpha * grad_theta L_i^Q(theta)`` on one task's batch.

    :return: ``(phi_i, L_i^Q(theta))``; ``phi_i`` stays differentiable in ``theta`` unless ``first_order``
    """
    loss = _batch_loss(q_net, params, batch, huber)
    grads = th.autograd.grad(loss, list(params.values()), create_graph=not first_order)
    return {name: p - alpha * g for (name, p), g in zip(params.items(), grads)}, loss


def meta_loss_loop(q_net: nn.Module, params: Params, inner: list[TDBatch], outer: list[TDBatch], alpha: float,
                   first_order: bool = False, huber: bool = False) -> tuple[th.Tensor, th.Tensor]:
    """Eq. 9, one task at a time: ``mean_i L_i^Q(phi_i(theta))`` with ``phi_i`` from :func:`inner_step`.

    :param inner: per task, the batch of the inner step
    :param outer: per task, a second batch for the outer loss
    :return: ``(outer loss, mean inner loss)``
    """
    outer_losses, inner_losses = [], []
    for inner_batch, outer_batch in zip(inner, outer):
        phi, inner_loss = inner_step(q_net, params, inner_batch, alpha, first_order, huber)  # eq. 8
        outer_losses.append(_batch_loss(q_net, phi, outer_batch, huber))  # eq. 9, task i's term
        inner_losses.append(inner_loss.detach())
    return th.stack(outer_losses).mean(), th.stack(inner_losses).mean()


def meta_loss_vmap(q_net: nn.Module, params: Params, inner: TDBatch, outer: TDBatch, alpha: float,
                   first_order: bool = False, huber: bool = False) -> tuple[th.Tensor, th.Tensor]:
    """Eq. 9 batched over tasks with ``torch.func.vmap``; same value and gradient as :func:`meta_loss_loop`.

    :param inner: the inner batches stacked over tasks (leading dim K, see :func:`stack_batches`)
    :param outer: the outer batches stacked the same way
    :return: ``(outer loss, mean inner loss)``
    """

    def loss(p: Params, obs: th.Tensor, actions: th.Tensor, targets: th.Tensor) -> th.Tensor:
        return _batch_loss(q_net, p, TDBatch(obs, actions, targets), huber)

    def one_task(p: Params, inner_b: TDBatch, outer_b: TDBatch) -> tuple[th.Tensor, th.Tensor]:
        grads, inner_loss = grad_and_value(loss)(p, *inner_b)
        if first_order:
            grads = {name: g.detach() for name, g in grads.items()}
        phi = {name: p[name] - alpha * grads[name] for name in p}  # eq. 8
        return loss(phi, *outer_b), inner_loss  # eq. 9, task i's term

    outer_losses, inner_losses = vmap(one_task, in_dims=(None, 0, 0), randomness="same")(params, inner, outer)
    return outer_losses.mean(), inner_losses.detach().mean()


def stack_batches(batches: list[TDBatch]) -> TDBatch:
    """Stack per-task batches of equal size into one :class:`TDBatch` with a leading task dimension."""
    return TDBatch(*(th.stack(parts) for parts in zip(*batches)))


def unstack_batches(batch: TDBatch) -> list[TDBatch]:
    """The per-task batches (views) of a :class:`TDBatch` with a leading task dimension; inverse of
    :func:`stack_batches`."""
    return [TDBatch(*parts) for parts in zip(*(x.unbind() for x in batch))]
