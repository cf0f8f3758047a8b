"""One observation through an MLP prior by numpy: what :meth:`~sb3_metashape.Prior.value` uses for MLP priors.

On one observation a small MLP costs torch mostly its per-module call overhead; a numpy matrix-vector product per
layer costs a fraction of it (``benchmarks/shaping_overhead.py`` and docs/prior.md give the numbers). Batches, and
every other network, are evaluated by torch.

The supported networks are plain stacks, with float32 parameters and no hooks, of ``Flatten`` (first, or on flat
features), ``Linear``, ``ReLU`` and ``Tanh`` in ``Sequential`` or SB3's ``FlattenExtractor``, ending with an MD3QN
value tail (``SqueezeLast``, or ``MaxOverActions`` for MDDQN). Module types are matched exactly: a subclass may
override ``forward``. The weights are views of the parameters, so in-place updates of the modules are seen.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from functools import partial

import numpy as np
import torch as th
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sb3_metashape.common.modules import MaxOverActions, SqueezeLast

_CONTAINERS = (nn.Sequential, FlattenExtractor)


def _linear(weight: np.ndarray, bias: np.ndarray | None, x: np.ndarray) -> np.ndarray:
    y = weight.dot(x)
    if bias is not None:
        y += bias
    return y


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0, out=x)


def _max(x: np.ndarray) -> np.ndarray:
    return x.max(keepdims=True)


def _leaves(modules: Iterable[nn.Module]) -> list[nn.Module] | None:
    """The modules applied in order, containers expanded; ``None`` if one has forward hooks."""
    leaves: list[nn.Module] = []
    for module in modules:
        if module._forward_hooks or module._forward_pre_hooks:
            return None
        if type(module) in _CONTAINERS:
            inner = _leaves(module.children())
            if inner is None:
                return None
            leaves += inner
        elif type(module) is not nn.Identity:
            leaves.append(module)
    return leaves


class NumpyMLP:
    """An MLP compiled by :func:`numpy_mlp`: the functions ``layers``, applied in order to the flat float32 input."""

    def __init__(self, layers: list[Callable[[np.ndarray], np.ndarray]]) -> None:
        self.layers = layers

    def __call__(self, observation: np.ndarray, scale: bool) -> float:
        """The value of one observation in the network's input layout (channel-first for images).

        :param observation: the observation
        :param scale: divide the float32 input by 255 first (SB3's image normalisation)
        """
        x = observation.reshape(-1).astype(np.float32)
        if scale:
            x /= np.float32(255.0)
        for layer in self.layers:
            x = layer(x)
        return float(x[0])


def numpy_mlp(modules: Iterable[nn.Module], input_ndim: int) -> NumpyMLP | None:
    """``modules`` as a :class:`NumpyMLP`, or ``None`` if they are not a supported MLP (see the module docstring).

    :param modules: the modules, applied in order (features extractor, then value head)
    :param input_ndim: number of dimensions of one observation as the network sees it
    """
    leaves = _leaves(modules)
    if not leaves or any(p.dtype != th.float32 for module in leaves for p in module.parameters()):
        return None
    layers: list[Callable[[np.ndarray], np.ndarray]] = []
    for index, module in enumerate(leaves):
        kind, last = type(module), index == len(leaves) - 1
        if kind is nn.Flatten and module.start_dim == 1 and module.end_dim == -1:
            continue  # the input is flattened first; on flat features it changes nothing
        if index == 0 and input_ndim > 1:
            return None  # a layer applied to an unflattened observation
        if kind is nn.Linear:
            bias = None if module.bias is None else module.bias.detach().numpy()
            layers.append(partial(_linear, module.weight.detach().numpy(), bias))
        elif kind is nn.ReLU:
            layers.append(_relu)
        elif kind is nn.Tanh:
            layers.append(np.tanh)
        elif kind is MaxOverActions and last:
            layers.append(_max)
        elif not (kind is SqueezeLast and last):
            return None
    return NumpyMLP(layers)
