"""Plain MLPs (``Linear``, ``ReLU``, ``Tanh``, flattening and the V-head tails) evaluated as numpy matmuls.

A :class:`~sb3_metashape.Prior` with such networks evaluates them this way on the CPU: for one observation per step
numpy's per-call cost is far below torch's, which is most of what shaping costs.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sb3_metashape.policies import MaxOverActions, SqueezeLast

__all__ = ["NumpyLayer", "numpy_mlp"]

#: one layer on the ``(n, 1, features)`` layout
NumpyLayer = Callable[[np.ndarray], np.ndarray]


def _leaves(modules: Iterable[nn.Module]) -> list[nn.Module] | None:
    """The modules that ``modules`` apply in order, containers expanded; ``None`` if one has forward hooks.

    Containers are ``Sequential`` and SB3's ``FlattenExtractor``, whose forward applies their children in order.
    """
    leaves: list[nn.Module] = []
    for module in modules:
        if module._forward_hooks or module._forward_pre_hooks:
            return None
        if type(module) in (nn.Sequential, FlattenExtractor):
            inner = _leaves(module.children())
            if inner is None:
                return None
            leaves += inner
        elif type(module) is not nn.Identity:
            leaves.append(module)
    return leaves


def numpy_mlp(modules: Iterable[nn.Module], input_rank: int) -> list[NumpyLayer] | None:
    """``modules`` as numpy functions on the ``(n, 1, features)`` layout, or ``None`` if they are not a plain MLP.

    Supported: ``Flatten()`` (first, or anywhere on flat features), ``Linear``, ``ReLU``, ``Tanh``, and last the value
    tails of :meth:`~sb3_metashape.policies.MD3QNetwork.prior_modules`. Types are matched exactly, so a subclass with
    its own ``forward`` goes to torch.

    :param modules: the modules, applied in order
    :param input_rank: rank of the network's input batch (2 for flat observations)
    """
    leaves = _leaves(modules)
    if leaves is None:
        return None
    layers: list[NumpyLayer] = []
    for index, module in enumerate(leaves):
        kind, last = type(module), index == len(leaves) - 1
        if kind is nn.Flatten and module.start_dim == 1 and module.end_dim == -1:
            continue  # the (n, 1, features) layout is already flat
        if input_rank > 2 and index == 0:
            return None  # a network that does not start by flattening its image-like input
        if kind is nn.Linear:
            fuse_relu = index + 1 < len(leaves) and type(leaves[index + 1]) is nn.ReLU
            layers.append(_numpy_linear(module, fuse_relu))
        elif kind is nn.ReLU:
            if index == 0 or type(leaves[index - 1]) is not nn.Linear:  # else fused into the linear layer
                layers.append(_numpy_relu)
        elif kind is nn.Tanh:
            layers.append(np.tanh)
        elif kind is MaxOverActions and last:
            layers.append(_numpy_max_last)
        elif not (kind is SqueezeLast and last):  # the final reshape to (n,) squeezes
            return None
    return layers


def _numpy_linear(module: nn.Linear, relu: bool = False) -> NumpyLayer:
    """``h @ W.T + b`` (then ReLU, in place, if ``relu``); ``W`` and ``b`` are views of the parameters, so in-place
    updates of the module are seen."""
    weight_t = module.weight.detach().numpy().T
    bias = None if module.bias is None else module.bias.detach().numpy()

    def linear(hidden: np.ndarray) -> np.ndarray:
        out = np.matmul(hidden, weight_t)
        if bias is not None:
            out += bias
        if relu:
            np.maximum(out, _ZERO, out=out)
        return out

    return linear


_ZERO = np.float32(0.0)


def _numpy_relu(hidden: np.ndarray) -> np.ndarray:
    return np.maximum(hidden, _ZERO)


def _numpy_max_last(hidden: np.ndarray) -> np.ndarray:
    return hidden.max(axis=-1)
