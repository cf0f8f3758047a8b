"""The eq. 9 meta-gradient of a ReLU-MLP MD3QN in closed form, without an autograd graph.

For the paper's CartPole network (flat observations, hidden layers of Linear + ReLU, a dueling or plain Q head) the
meta-gradient of ``mean_i L_i(phi_i(theta))``, ``phi_i = theta - alpha grad L_i(theta)`` (eq. 8), is

    ``G = mean_i (I - alpha H_i) u_i``,  ``u_i = grad L_i^outer(phi_i)``,  ``H_i = hessian L_i^inner(theta)``

(first order: ``G = mean_i u_i``). This module writes out the forward pass, the backward pass and the
Hessian-vector product ``H_i u_i`` (Pearlmutter's R-operator: the backward pass differentiated along ``u_i``) as
batched matmuls over tasks. Within a linear region of the network (fixed ReLU pattern and fixed greedy action of the
``max`` in eq. 7) the TD loss is a quadratic in each layer's output, so the product needs only the masks of the
inner forward pass. At the sizes of the paper's CartPole net this is several times faster than autograd's double
backward, whose per-operator cost dominates there. :func:`meta_loss_analytic` returns the outer loss with this
gradient attached, like the other forms in :mod:`sb3_metashape.maml`; the tests check it against them.
"""

from __future__ import annotations

from typing import Any

import torch as th
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sb3_metashape.maml import TDBatch
from sb3_metashape.policies import MD3QNetwork
from sb3_metashape.task_batched import task_linear

__all__ = ["meta_loss_analytic", "supports_analytic_meta_gradient"]

Params = dict[str, th.Tensor]
Layers = list[tuple[th.Tensor, th.Tensor]]  # (weight (.., out, in), bias (.., out)) per linear layer


def supports_analytic_meta_gradient(q_net: nn.Module) -> bool:
    """Whether ``q_net`` is an MD3QN network :func:`meta_loss_analytic` covers: a ``FlattenExtractor``, a trunk of
    ``Linear`` (with bias) + ``ReLU`` pairs, and linear heads with biases."""
    if not isinstance(q_net, MD3QNetwork) or type(q_net.features_extractor) is not FlattenExtractor:
        return False
    trunk = list(q_net.trunk)
    pairs_ok = len(trunk) % 2 == 0 and all(
        type(linear) is nn.Linear and linear.bias is not None and type(relu) is nn.ReLU
        for linear, relu in zip(trunk[::2], trunk[1::2])
    )
    heads = [q_net.value_head, q_net.advantage_head] if q_net.dueling else [q_net.q_head]
    return pairs_ok and all(head.bias is not None for head in heads)


def _head_names(q_net: MD3QNetwork) -> list[str]:
    return ["value_head", "advantage_head"] if q_net.dueling else ["q_head"]


def _layers(q_net: MD3QNetwork, params: Params) -> Layers:
    """Trunk layers, then the head(s) as one layer (dueling: output 0 is V, the others A)."""
    layers = [(params[f"trunk.{i}.weight"], params[f"trunk.{i}.bias"]) for i in range(0, len(q_net.trunk), 2)]
    heads = _head_names(q_net)
    layers.append((th.cat([params[f"{h}.weight"] for h in heads]), th.cat([params[f"{h}.bias"] for h in heads])))
    return layers


def _forward(layers: Layers, x: th.Tensor) -> tuple[th.Tensor, list[th.Tensor], list[th.Tensor]]:
    """Head output ``(K, B, n_out)``, each layer's input, and the ReLU masks (0/1 floats)."""
    inputs, masks = [x], []
    for weight, bias in layers[:-1]:
        z = task_linear(inputs[-1], weight, bias)
        masks.append((z > 0).to(z.dtype))
        inputs.append(z * masks[-1])
    return task_linear(inputs[-1], *layers[-1]), inputs, masks


def _selector(head: th.Tensor, actions: th.Tensor, dueling: bool) -> th.Tensor:
    """``S`` with ``Q(s, a_taken) = sum(S * head)``: eq. 7 ``V + A(a) - A(argmax A)``, or the plain Q head's ``Q(a)``."""
    n_out = head.shape[-1]
    if not dueling:
        return th.nn.functional.one_hot(actions, n_out).to(head.dtype)
    advantage = head[..., 1:]
    selector = th.zeros_like(head)
    selector[..., 0] = 1.0
    selector[..., 1:].scatter_add_(-1, actions.unsqueeze(-1), th.ones_like(head[..., :1]))
    selector[..., 1:].scatter_add_(-1, advantage.argmax(dim=-1, keepdim=True), -th.ones_like(head[..., :1]))
    return selector


def _td_terms(head: th.Tensor, batch: TDBatch, dueling: bool, huber: bool
              ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor | float]:
    """Per-task loss ``(K,)``, the selector, and the loss's first and second derivatives in ``Q(s, a)`` (``(K, B)``,
    divided by B for the mean)."""
    selector = _selector(head, batch.actions.long(), dueling)
    error = (selector * head).sum(-1) - batch.targets
    n = error.shape[-1]
    if huber:  # smooth L1 with beta 1, as F.smooth_l1_loss
        small = error.abs() < 1.0
        loss = th.where(small, 0.5 * error.square(), error.abs() - 0.5)
        return loss.mean(-1), selector, th.where(small, error, error.sign()) / n, small.to(error.dtype) / n
    return error.square().mean(-1), selector, 2.0 * error / n, 2.0 / n


def _backward(layers: Layers, inputs: list[th.Tensor], masks: list[th.Tensor], delta: th.Tensor
              ) -> tuple[Layers, list[th.Tensor]]:
    """Per-task gradients ``(K, out, in)``, ``(K, out)`` of each layer, and the gradient at each layer's output."""
    grads: Layers = []
    deltas = []
    for index in reversed(range(len(layers))):
        deltas.append(delta)
        grads.append((th.matmul(delta.transpose(-1, -2), inputs[index]), delta.sum(-2)))
        if index:
            delta = th.matmul(delta, layers[index][0]) * masks[index - 1]
    return grads[::-1], deltas[::-1]


def _hessian_vector_product(layers: Layers, inputs: list[th.Tensor], masks: list[th.Tensor], deltas: list[th.Tensor],
                            selector: th.Tensor, second: th.Tensor | float, direction: Layers) -> Layers:
    """``H_i v_i`` of the inner loss at theta for each task's direction ``v_i``: the R-operator along ``v_i`` of the
    forward pass, then of the backward pass (ReLU's second derivative is 0)."""
    r_input = None  # R{input of the layer}; the observations do not depend on theta
    r_inputs = [r_input]
    for index, ((weight, _), (v_weight, v_bias)) in enumerate(zip(layers, direction)):
        r_z = task_linear(inputs[index], v_weight, v_bias)
        if r_input is not None:
            r_z = r_z + th.matmul(r_input, weight.transpose(-1, -2))
        if index < len(layers) - 1:
            r_input = r_z * masks[index]
            r_inputs.append(r_input)
    r_delta = (second * (selector * r_z).sum(-1)).unsqueeze(-1) * selector
    products: Layers = []
    for index in reversed(range(len(layers))):
        r_weight = th.matmul(r_delta.transpose(-1, -2), inputs[index])
        if r_inputs[index] is not None:
            r_weight = r_weight + th.matmul(deltas[index].transpose(-1, -2), r_inputs[index])
        products.append((r_weight, r_delta.sum(-2)))
        if index:
            r_delta = (th.matmul(r_delta, layers[index][0])
                       + th.matmul(deltas[index], direction[index][0])) * masks[index - 1]
    return products[::-1]


def _observations(q_net: MD3QNetwork, obs: th.Tensor) -> th.Tensor:
    return preprocess_obs(obs, q_net.observation_space, q_net.normalize_images).flatten(start_dim=2)


def _meta_gradient(q_net: MD3QNetwork, params: Params, inner: TDBatch, outer: TDBatch, alpha: float,
                   first_order: bool, huber: bool) -> tuple[th.Tensor, th.Tensor, Params]:
    """``(outer loss, mean inner loss, meta-gradient by parameter name)``."""
    theta = _layers(q_net, params)
    head, inputs, masks = _forward(theta, _observations(q_net, inner.observations))
    inner_losses, selector, first, second = _td_terms(head, inner, q_net.dueling, huber)
    grads, deltas = _backward(theta, inputs, masks, first.unsqueeze(-1) * selector)
    phi = [(w - alpha * gw, b - alpha * gb) for (w, b), (gw, gb) in zip(theta, grads)]  # eq. 8, all tasks
    outer_head, outer_inputs, outer_masks = _forward(phi, _observations(q_net, outer.observations))
    outer_losses, outer_selector, outer_first, _ = _td_terms(outer_head, outer, q_net.dueling, huber)
    at_phi, _ = _backward(phi, outer_inputs, outer_masks, outer_first.unsqueeze(-1) * outer_selector)
    if first_order:
        meta = at_phi
    else:  # (I - alpha H_i) u_i
        products = _hessian_vector_product(theta, inputs, masks, deltas, selector, second, at_phi)
        meta = [(uw - alpha * hw, ub - alpha * hb) for (uw, ub), (hw, hb) in zip(at_phi, products)]
    by_name: Params = {}
    for i, (weight, bias) in zip(range(0, len(q_net.trunk), 2), meta[:-1]):
        by_name[f"trunk.{i}.weight"], by_name[f"trunk.{i}.bias"] = weight.mean(0), bias.mean(0)
    head_weight, head_bias = meta[-1]
    sizes = [params[f"{h}.bias"].shape[0] for h in _head_names(q_net)]
    for name, weight, bias in zip(_head_names(q_net), head_weight.split(sizes, dim=1), head_bias.split(sizes, dim=1)):
        by_name[f"{name}.weight"], by_name[f"{name}.bias"] = weight.mean(0), bias.mean(0)
    return outer_losses.mean(), inner_losses.mean(), by_name


class _MetaLoss(th.autograd.Function):
    """The outer loss as a function of theta, with the closed-form meta-gradient as its backward."""

    @staticmethod
    def forward(ctx: Any, q_net: MD3QNetwork, names: list[str], inner: TDBatch, outer: TDBatch, alpha: float,
                first_order: bool, huber: bool, *values: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        params = dict(zip(names, values))
        outer_loss, inner_loss, grads = _meta_gradient(q_net, params, inner, outer, alpha, first_order, huber)
        ctx.grads = [grads[name] for name in names]
        ctx.mark_non_differentiable(inner_loss)
        return outer_loss, inner_loss

    @staticmethod
    def backward(ctx: Any, grad_outer: th.Tensor, _grad_inner: th.Tensor) -> tuple[Any, ...]:
        return (None,) * 7 + tuple(grad_outer * grad for grad in ctx.grads)


def meta_loss_analytic(q_net: MD3QNetwork, params: Params, inner: TDBatch, outer: TDBatch, alpha: float,
                       first_order: bool = False, huber: bool = False) -> tuple[th.Tensor, th.Tensor]:
    """Eq. 9 for a network :func:`supports_analytic_meta_gradient` covers, with the meta-gradient in closed form;
    same value and gradient as :func:`~sb3_metashape.maml.meta_loss_loop` (up to float rounding).

    :param inner: the inner batches stacked over tasks (leading dim K)
    :param outer: the outer batches stacked the same way
    :return: ``(outer loss, mean inner loss)``; the outer loss carries the meta-gradient to ``params``
    """
    if set(params) != {name for name, _ in q_net.named_parameters()}:
        raise ValueError("params must hold every parameter of q_net")
    names = list(params)
    return _MetaLoss.apply(q_net, names, inner, outer, alpha, first_order, huber, *params.values())
