"""The eq. 9 meta-gradient of a ReLU-MLP MD3QN in closed form, without an autograd graph.

For the paper's CartPole network (flat observations, hidden layers of Linear + ReLU, a dueling or plain Q head) the
meta-gradient of ``mean_i L_i(phi_i(theta))``, ``phi_i = theta - alpha grad L_i(theta)`` (eq. 8), is

    ``G = mean_i (I - alpha H_i) u_i``,  ``u_i = grad L_i^outer(phi_i)``,  ``H_i = hessian L_i^inner(theta)``

(first order: ``G = mean_i u_i``). This module writes out the forward pass, the backward pass and the
Hessian-vector product ``H_i u_i`` (Pearlmutter's R-operator: the backward pass differentiated along ``u_i``) as
numpy matrix products: one product over all tasks' rows where the weights are theta's, a stack of per-task products
where they are ``phi_i``'s or ``u_i``'s. Within a linear region of the network (fixed ReLU pattern and fixed greedy
action of the ``max`` in eq. 7) the TD loss is a quadratic in each layer's output, so the product needs only the
masks of the inner forward pass. At the sizes of the paper's CartPole net the cost is the number of array
operations, not arithmetic, and numpy's per-call cost is a fraction of torch's. So this is about 6x faster than
autograd's double backward through vmap. It costs 1.3-1.5x a plain TD gradient by autograd, and about 2x the
plain gradient in closed form, :func:`analytic_td_gradient` (``benchmarks/meta_gradient_forms.py``).

:func:`analytic_meta_gradient` returns the gradient itself, which ``MetaDQN`` hands to its optimizer.
:func:`analytic_td_gradient` is the plain TD gradient by the same machinery (no inner step), ``NaiveAveragingDQN``'s
update, so that the two methods differ only by what MAML adds.
:func:`meta_loss_analytic` returns the outer loss with this gradient attached, like the other forms in
:mod:`sb3_metashape.meta_dqn.maml`; the tests check it against them.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sb3_metashape.meta_dqn.maml import TDBatch
from sb3_metashape.meta_dqn.policies import MD3QNetwork

__all__ = ["analytic_meta_gradient", "analytic_td_gradient", "meta_loss_analytic", "supports_analytic_meta_gradient"]

Params = dict[str, th.Tensor]
Layers = list[tuple[np.ndarray, np.ndarray]]  # (weight (.., out, in), bias (.., out)) per linear layer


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


def _numpy(tensor: th.Tensor) -> np.ndarray:
    return tensor.detach().cpu().numpy()


def _layers(q_net: MD3QNetwork, params: Params) -> Layers:
    """Trunk layers, then the head(s) as one layer (dueling: output 0 is V, the others A)."""
    layers = [(_numpy(params[f"trunk.{i}.weight"]), _numpy(params[f"trunk.{i}.bias"]))
              for i in range(0, len(q_net.trunk), 2)]
    heads = _head_names(q_net)
    layers.append((np.concatenate([_numpy(params[f"{h}.weight"]) for h in heads]),
                   np.concatenate([_numpy(params[f"{h}.bias"]) for h in heads])))
    return layers


def _linear(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """``x W^T + b`` for inputs ``(K, B, in)`` and a weight shared by the tasks, ``(out, in)`` (one matrix product for
    all tasks), or one per task, ``(K, out, in)`` (bias ``(out,)`` or ``(K, out)`` likewise)."""
    if weight.ndim == 2:
        out = x.reshape(-1, x.shape[-1]) @ weight.T
        out += bias
        return out.reshape(*x.shape[:-1], -1)
    out = np.matmul(x, weight.transpose(0, 2, 1))
    out += bias[:, None, :]
    return out


def _back_linear(delta: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """``delta W``: the gradient at a linear layer's input from the gradient at its output, ``(K, B, out)``."""
    if weight.ndim == 2:
        return (delta.reshape(-1, delta.shape[-1]) @ weight).reshape(*delta.shape[:-1], -1)
    return np.matmul(delta, weight)


def _outer_product(delta: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """Per-task weight gradient ``delta^T x``, ``(K, out, in)``."""
    return np.matmul(delta.transpose(0, 2, 1), inputs)


@functools.lru_cache(maxsize=32)
def _ones(n: int, dtype: np.dtype) -> np.ndarray:
    ones = np.ones(n, dtype)
    ones.flags.writeable = False
    return ones


@functools.lru_cache(maxsize=32)
def _eye(n: int, dtype: np.dtype) -> np.ndarray:
    eye = np.eye(n, dtype=dtype)
    eye.flags.writeable = False
    return eye


def _row_sum(x: np.ndarray) -> np.ndarray:
    """``x.sum(-2)`` as a product with a vector of ones: several times faster than numpy's reduction on these shapes."""
    return _ones(x.shape[-2], x.dtype) @ x


def _selected(selector: np.ndarray, head: np.ndarray) -> np.ndarray:
    """``sum(S * head, -1)``, ``(K, B)``."""
    return np.einsum("kbo,kbo->kb", selector, head)


def _forward(layers: Layers, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Head output ``(K, B, n_out)``, each layer's input, and the ReLU masks (booleans)."""
    inputs, masks = [x], []
    for weight, bias in layers[:-1]:
        z = _linear(inputs[-1], weight, bias)
        masks.append(z > 0)
        inputs.append(np.maximum(z, 0, out=z))
    return _linear(inputs[-1], *layers[-1]), inputs, masks


def _selector(head: np.ndarray, actions: np.ndarray, dueling: bool) -> np.ndarray:
    """``S`` with ``Q(s, a_taken) = sum(S * head)``: eq. 7 ``V + A(a) - A(argmax A)``, or the plain Q head's
    ``Q(a)``."""
    if not dueling:
        return _eye(head.shape[-1], head.dtype)[actions]
    one_hot = _eye(head.shape[-1] - 1, head.dtype)
    selector = np.empty_like(head)
    selector[..., 0] = 1.0
    selector[..., 1:] = one_hot[actions] - one_hot[head[..., 1:].argmax(-1)]
    return selector


def _td_terms(head: np.ndarray, batch: TDBatch, dueling: bool, huber: bool
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | float]:
    """Per-task loss ``(K,)``, the selector, and the loss's first and second derivatives in ``Q(s, a)`` (``(K, B)``,
    divided by B for the mean)."""
    selector = _selector(head, _numpy(batch.actions), dueling)
    error = _selected(selector, head) - _numpy(batch.targets).astype(head.dtype, copy=False)
    n = error.shape[-1]
    if huber:  # smooth L1 with beta 1, as F.smooth_l1_loss
        size = np.abs(error)
        small = size < 1.0
        loss = np.where(small, 0.5 * error * error, size - 0.5)
        return loss.mean(-1), selector, np.where(small, error, np.sign(error)) / n, small.astype(error.dtype) / n
    return (error * error).mean(-1), selector, (2.0 / n) * error, 2.0 / n


def _backward(layers: Layers, inputs: list[np.ndarray], masks: list[np.ndarray], delta: np.ndarray,
              per_task: bool = True) -> tuple[Layers, list[np.ndarray]]:
    """Gradients of each layer, per task ``(K, out, in)``, ``(K, out)`` or (``per_task=False``) their sum over tasks
    (one matrix product over all tasks' rows), and the gradient at each layer's output."""
    grads: Layers = []
    deltas = []
    for index in reversed(range(len(layers))):
        deltas.append(delta)
        grads.append(_weight_gradient(delta, inputs[index], per_task))
        if index:
            delta = _back_linear(delta, layers[index][0])
            delta *= masks[index - 1]
    return grads[::-1], deltas[::-1]


def _weight_gradient(delta: np.ndarray, inputs: np.ndarray, per_task: bool) -> tuple[np.ndarray, np.ndarray]:
    """A linear layer's weight and bias gradients from the gradient at its output: per task, or their sum over tasks
    (the caller divides once, at the end)."""
    if per_task:
        return _outer_product(delta, inputs), _row_sum(delta)
    rows = delta.reshape(-1, delta.shape[-1])
    return rows.T @ inputs.reshape(-1, inputs.shape[-1]), _row_sum(rows)


def _hessian_vector_product(layers: Layers, inputs: list[np.ndarray], masks: list[np.ndarray],
                            deltas: list[np.ndarray], selector: np.ndarray, second: np.ndarray | float,
                            direction: Layers) -> Layers:
    """``sum_i H_i v_i`` of the inner loss at theta, for each task's direction ``v_i``: the R-operator along ``v_i``
    of the forward pass, then of the backward pass (ReLU's second derivative is 0), summed over tasks."""
    r_input = None  # R{input of the layer}; the observations do not depend on theta
    r_inputs: list[np.ndarray | None] = [r_input]
    for index, ((weight, _), (v_weight, v_bias)) in enumerate(zip(layers, direction)):
        r_z = _linear(inputs[index], v_weight, v_bias)
        if r_input is not None:
            r_z += _back_linear(r_input, weight.T)
        if index < len(layers) - 1:
            r_input = r_z * masks[index]
            r_inputs.append(r_input)
    r_delta = (second * _selected(selector, r_z))[..., None] * selector
    products: Layers = []
    for index in reversed(range(len(layers))):
        r_weight, r_bias = _weight_gradient(r_delta, inputs[index], per_task=False)
        if r_inputs[index] is not None:
            r_weight += _weight_gradient(deltas[index], r_inputs[index], per_task=False)[0]
        products.append((r_weight, r_bias))
        if index:
            r_delta = _back_linear(r_delta, layers[index][0]) + np.matmul(deltas[index], direction[index][0])
            r_delta *= masks[index - 1]
    return products[::-1]


def _observations(q_net: MD3QNetwork, obs: th.Tensor, dtype: np.dtype) -> np.ndarray:
    flat = preprocess_obs(obs, q_net.observation_space, q_net.normalize_images).flatten(start_dim=2)
    return _numpy(flat).astype(dtype, copy=False)


def analytic_meta_gradient(q_net: MD3QNetwork, params: Params, inner: TDBatch, outer: TDBatch, alpha: float,
                           first_order: bool = False, huber: bool = False) -> tuple[float, float, Params]:
    """The eq. 9 outer loss, the mean inner loss and the meta-gradient of a network
    :func:`supports_analytic_meta_gradient` covers, without autograd; :func:`meta_loss_analytic` attaches it to the
    loss instead.

    :param q_net: the network (its structure; the values are ``params``)
    :param params: theta, every parameter of ``q_net`` by name (CPU tensors are read without a copy)
    :param inner: the inner batches stacked over tasks (leading dim K)
    :param outer: the outer batches stacked the same way
    :param alpha: the inner step size of eq. 8
    :param first_order: drop the Hessian term (first-order MAML)
    :param huber: Huber (smooth L1) TD loss instead of the squared error
    :return: ``(outer loss, mean inner loss, meta-gradient by parameter name)``, the gradients on ``params``'
        device
    """
    theta = _layers(q_net, params)
    dtype = theta[0][0].dtype
    head, inputs, masks = _forward(theta, _observations(q_net, inner.observations, dtype))
    inner_losses, selector, first, second = _td_terms(head, inner, q_net.dueling, huber)
    grads, deltas = _backward(theta, inputs, masks, first[..., None] * selector)
    phi = [(w - alpha * gw, b - alpha * gb) for (w, b), (gw, gb) in zip(theta, grads)]  # eq. 8, all tasks
    outer_head, outer_inputs, outer_masks = _forward(phi, _observations(q_net, outer.observations, dtype))
    outer_losses, outer_selector, outer_first, _ = _td_terms(outer_head, outer, q_net.dueling, huber)
    at_phi, _ = _backward(phi, outer_inputs, outer_masks, outer_first[..., None] * outer_selector,
                          per_task=not first_order)  # u_i per task: the directions of H_i u_i
    n_tasks = len(head)
    if first_order:  # mean_i u_i
        meta = [(u_weight / n_tasks, u_bias / n_tasks) for u_weight, u_bias in at_phi]
    else:  # mean_i (I - alpha H_i) u_i
        products = _hessian_vector_product(theta, inputs, masks, deltas, selector, second, at_phi)
        meta = [((u_weight.sum(0) - alpha * h_weight) / n_tasks, (u_bias.sum(0) - alpha * h_bias) / n_tasks)
                for (u_weight, u_bias), (h_weight, h_bias) in zip(at_phi, products)]
    return float(outer_losses.mean()), float(inner_losses.mean()), _by_name(q_net, params, meta)


def analytic_td_gradient(q_net: MD3QNetwork, params: Params, batch: TDBatch,
                         huber: bool = False) -> tuple[float, Params]:
    """The plain TD loss of one batch (naive averaging's Q-learning update) and its gradient, by the same closed
    form as :func:`analytic_meta_gradient` without the inner step: the same value and gradient as autograd's
    :func:`~sb3_metashape.meta_dqn.maml.td_loss` up to float rounding.

    :param q_net: the network (its structure; the values are ``params``)
    :param params: theta, every parameter of ``q_net`` by name
    :param batch: one batch with a leading dimension of 1, as ``_td_batches(samples, 1)`` gives it
    :param huber: Huber (smooth L1) TD loss instead of the squared error
    :return: ``(loss, gradient by parameter name)``, the gradients on ``params``' device
    """
    if batch.actions.shape[0] != 1:  # the backward pass sums over the leading dim, the loss would average over it
        raise ValueError(f"give one batch with a leading dimension of 1, got {batch.actions.shape[0]}")
    theta = _layers(q_net, params)
    head, inputs, masks = _forward(theta, _observations(q_net, batch.observations, theta[0][0].dtype))
    losses, selector, first, _ = _td_terms(head, batch, q_net.dueling, huber)
    grads, _ = _backward(theta, inputs, masks, first[..., None] * selector, per_task=False)
    return float(losses.mean()), _by_name(q_net, params, grads)


def _by_name(q_net: MD3QNetwork, params: Params, layers: Layers) -> Params:
    """Gradients by layer (trunk, then the heads as one layer) as tensors by parameter name, on ``params``' device."""
    by_name: dict[str, np.ndarray] = {}
    for i, (weight, bias) in zip(range(0, len(q_net.trunk), 2), layers[:-1]):
        by_name[f"trunk.{i}.weight"], by_name[f"trunk.{i}.bias"] = weight, bias
    head_weight, head_bias = layers[-1]
    start = 0
    for name in _head_names(q_net):
        stop = start + params[f"{name}.bias"].shape[0]
        by_name[f"{name}.weight"], by_name[f"{name}.bias"] = head_weight[start:stop], head_bias[start:stop]
        start = stop
    device = params[f"{_head_names(q_net)[0]}.bias"].device
    tensors = {name: th.from_numpy(value) for name, value in by_name.items()}  # row slices: contiguous
    if device.type != "cpu":
        tensors = {name: tensor.to(device) for name, tensor in tensors.items()}
    return tensors


class _MetaLoss(th.autograd.Function):
    """The outer loss as a function of theta, with the closed-form meta-gradient as its backward."""

    @staticmethod
    def forward(ctx: Any, q_net: MD3QNetwork, names: list[str], inner: TDBatch, outer: TDBatch, alpha: float,
                first_order: bool, huber: bool, *values: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        params = dict(zip(names, values))
        outer_loss, inner_loss, grads = analytic_meta_gradient(q_net, params, inner, outer, alpha, first_order, huber)
        ctx.grads = [grads[name] for name in names]
        inner_tensor = values[0].new_tensor(inner_loss)
        ctx.mark_non_differentiable(inner_tensor)
        return values[0].new_tensor(outer_loss), inner_tensor

    @staticmethod
    def backward(ctx: Any, grad_outer: th.Tensor, _grad_inner: th.Tensor) -> tuple[Any, ...]:
        return (None,) * 7 + tuple(grad_outer * grad for grad in ctx.grads)


def meta_loss_analytic(q_net: MD3QNetwork, params: Params, inner: TDBatch, outer: TDBatch, alpha: float,
                       first_order: bool = False, huber: bool = False) -> tuple[th.Tensor, th.Tensor]:
    """Eq. 9 for a network :func:`supports_analytic_meta_gradient` covers, with the meta-gradient in closed form;
    same value and gradient as :func:`~sb3_metashape.meta_dqn.maml.meta_loss_loop` (up to float rounding).

    :param inner: the inner batches stacked over tasks (leading dim K)
    :param outer: the outer batches stacked the same way
    :return: ``(outer loss, mean inner loss)``; the outer loss carries the meta-gradient to ``params``
    """
    if set(params) != {name for name, _ in q_net.named_parameters()}:
        raise ValueError("params must hold every parameter of q_net")
    names = list(params)
    return _MetaLoss.apply(q_net, names, inner, outer, alpha, first_order, huber, *params.values())
