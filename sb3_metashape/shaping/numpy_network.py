"""Small networks (``Conv2d``, ``Linear``, ``ReLU``, ``Tanh``, flattening and the V-head tails) evaluated by numpy.

A :class:`~sb3_metashape.Prior` with such networks evaluates them this way on the CPU. For one observation per step
numpy's per-call cost is far below torch's, which is most of what shaping costs: a CartPole MLP prior takes about
5 µs, a NatureCNN prior on a 64x64 frame about 200 µs against 431-665 µs in torch
(``benchmarks/shaping_overhead.py``).

Each batch shape gets a *plan* the first time it is seen: a buffer for every layer's output, every view made once (a
convolution's strided patch view included), and a flat list of numpy calls that write into those buffers
(``out=``). A call converts the batch into the plan's input buffer and runs the list: no allocation and no view
construction per call, which is a good part of the cost on one observation. A batch of more than
:data:`PLAN_BATCH` observations is evaluated in chunks of that size, so a plan's buffers stay small. Plans are kept
per thread (threads never share buffers), for the :data:`PLANS_PER_THREAD` batch shapes used last.

Every product is a stack of one matrix product per observation (numpy's ``matmul`` on an ``(n, rows, features)``
stack calls BLAS once per observation, and for one observation a linear layer makes the same matrix-vector product),
so a value never depends on the batch it is evaluated in. That re-reads the weights once per observation: for
networks with convolutions torch's batched kernels win from about 5 observations on (NatureCNN on 64x64 frames), so
:attr:`NumpyNetwork.max_batch` caps the batches numpy takes.

Two layouts flow between the layers: images as ``(n, height, width, channels)`` float32 (channel-last, so that a
convolution's patches are copied in long contiguous runs) and flat features as ``(n, 1, features)``. All weights
are views of the parameters (convolutions need them in ``channels_last`` memory), so in-place updates of the
modules are seen; a parameter given a new tensor (``p.data = ...``) is not, and needs the network compiled again.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable
from functools import partial
from typing import Protocol

import numpy as np
import torch as th
from numpy.lib.stride_tricks import as_strided
from stable_baselines3.common.torch_layers import FlattenExtractor, NatureCNN
from torch import nn

from sb3_metashape.common.extractors import MazeCNN
from sb3_metashape.meta_dqn.policies import MaxOverActions, SqueezeLast

__all__ = ["NumpyNetwork", "numpy_network", "MAX_CONV_BATCH", "PLAN_BATCH", "PLANS_PER_THREAD"]

#: one numpy call of a plan, its arguments bound (it reads and writes the plan's buffers)
Call = Callable[[], object]

#: the largest batch a network with convolutions is evaluated on by numpy (torch's batched kernels are faster beyond:
#: 662 against 709 µs for 4 NatureCNN frames, 938 against 798 µs for 6, on one CPU thread)
MAX_CONV_BATCH = 4

#: the most observations one plan evaluates (larger batches go in chunks of this size)
PLAN_BATCH = 64

#: how many batch shapes each thread keeps a plan for (the one used least recently is dropped first)
PLANS_PER_THREAD = 8

#: containers whose ``forward`` applies their children in order (types matched exactly: a subclass may override it)
_CONTAINERS = (nn.Sequential, FlattenExtractor, NatureCNN, MazeCNN)

_ZERO = np.zeros((), np.float32)  # ReLU's other operand (a 0-d array: no scalar conversion per call)


class NumpyLayer(Protocol):
    """A layer of a :class:`NumpyNetwork`."""

    def bind(self, hidden: np.ndarray) -> tuple[list[Call], np.ndarray]:
        """The calls that compute the layer from the buffer ``hidden`` (an image batch ``(n, h, w, c)`` or a flat
        batch ``(n, 1, features)``), and the buffer they leave the result in (``hidden`` itself if in place)."""


class NumpyNetwork:
    """A network compiled to numpy layers by :func:`numpy_network`.

    :param layers: the layers, applied in order
    :param image_input: whether the first layer is a convolution (input taken to the channel-last image layout) or
        not (input flattened)
    :param max_batch: the largest batch to evaluate by numpy (``None``: any), see :meth:`takes`
    """

    def __init__(self, layers: list[NumpyLayer], image_input: bool, max_batch: int | None = None) -> None:
        self.layers = layers
        self.image_input = image_input
        self.max_batch = max_batch
        self._plans = threading.local()

    def takes(self, batch_size: int) -> bool:
        """Whether numpy should evaluate a batch of ``batch_size`` observations (else the torch modules are faster).

        :param batch_size: number of observations
        """
        return self.max_batch is None or batch_size <= self.max_batch

    def __call__(self, observations: np.ndarray, scale: float | None = None) -> np.ndarray:
        """Outputs of a batch in the network's input layout (channel-first for images), as float32 ``(n, outputs)``.

        :param observations: the batch, shape ``(n, *input_shape)``
        :param scale: divide the float32 input by this first (SB3's image normalisation), if given
        """
        n = len(observations)
        if n <= PLAN_BATCH:  # one plan (an empty batch too, through its empty plan)
            return self._plan(observations.shape).run(observations, scale).copy()
        chunks = [self(observations[start:start + PLAN_BATCH], scale) for start in range(0, n, PLAN_BATCH)]
        return np.concatenate(chunks)

    def one(self, observation: np.ndarray, scale: float | None = None) -> list[float]:
        """Outputs of one observation, as Python floats: the row of ``self(observation[None])``, bit for bit.

        :param observation: one observation in the network's input layout
        :param scale: as in :meth:`__call__`
        """
        return self._plan((1, *observation.shape)).run(observation[None], scale)[0].tolist()

    def _plan(self, shape: tuple[int, ...]) -> _Plan:
        """This thread's plan for batches of ``shape`` (up to :data:`PLAN_BATCH` observations), made now if there
        is none; the plans are kept in the order of their last use."""
        plans: dict[tuple[int, ...], _Plan] = self._plans.__dict__
        plan = plans.pop(shape, None)
        if plan is None:
            plan = _Plan(self.layers, shape, self.image_input)
            if len(plans) >= PLANS_PER_THREAD:
                del plans[next(iter(plans))]  # the least recently used
        plans[shape] = plan
        return plan


class _Plan:
    """The buffers and calls that evaluate a network on batches of one shape.

    :param layers: the network's layers
    :param shape: the batch's shape, ``(n, *input_shape)`` (channel-first for images)
    :param image_input: whether the network starts with a convolution
    """

    def __init__(self, layers: list[NumpyLayer], shape: tuple[int, ...], image_input: bool) -> None:
        n = shape[0]
        if image_input:  # (n, c, h, w) -> (n, h, w, c)
            self.input = np.empty((n, *shape[2:], shape[1]), np.float32)
            hidden = self.input
        else:  # (n, features), seen by the layers as (n, 1, features)
            self.input = np.empty((n, math.prod(shape[1:])), np.float32)
            hidden = self.input.reshape(n, 1, -1)
        self.image_input = image_input
        self.calls: list[Call] = []
        for layer in layers:
            calls, hidden = layer.bind(hidden)
            self.calls += calls
        self.output = hidden.reshape(n, -1)

    def run(self, observations: np.ndarray, scale: float | None) -> np.ndarray:
        """Evaluate the batch; the result is the plan's output buffer, ``(n, outputs)`` (overwritten by the next run).

        :param observations: the batch, of the plan's shape
        :param scale: as in :meth:`NumpyNetwork.__call__`
        """
        if self.image_input:
            observations = observations.transpose(0, 2, 3, 1)  # a view of channel-last frames
        elif observations.ndim != 2:
            observations = observations.reshape(len(observations), -1)
        if scale is None:
            self.input[...] = observations  # as astype(float32)
        else:  # as preprocess_obs: float32 / 255, in one pass
            np.divide(observations, np.float32(scale), out=self.input, dtype=np.float32, casting="unsafe")
        for call in self.calls:
            call()
        return self.output


def _leaves(modules: Iterable[nn.Module]) -> list[nn.Module] | None:
    """The modules that ``modules`` apply in order, containers expanded; ``None`` if one has forward hooks."""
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


def numpy_network(modules: Iterable[nn.Module], input_rank: int) -> NumpyNetwork | None:
    """``modules`` as a :class:`NumpyNetwork`, or ``None`` if they are not in the supported subset.

    Supported, with float32 parameters: ``Conv2d`` (zero padding, no dilation or groups) on channel-first image
    input, ``Flatten()`` (first, after the convolutions, or anywhere on flat features), ``Linear``, ``ReLU``,
    ``Tanh``, in ``Sequential``, SB3's ``FlattenExtractor`` and ``NatureCNN`` and
    :class:`~sb3_metashape.common.extractors.MazeCNN`, and last the value tails of
    :meth:`~sb3_metashape.meta_dqn.policies.MD3QNetwork.prior_modules`. Types are matched exactly, so a subclass with its own
    ``forward`` goes to torch.

    :param modules: the modules, applied in order
    :param input_rank: rank of the network's input batch (2 for flat observations, 4 for images)
    """
    leaves = _leaves(modules)
    if not leaves or any(p.dtype != th.float32 for module in leaves for p in module.parameters()):
        return None  # the plans' buffers are float32
    image_input = type(leaves[0]) is nn.Conv2d
    if image_input and input_rank != 4:
        return None
    image = image_input  # the current layout
    layers: list[NumpyLayer] = []
    for index, module in enumerate(leaves):
        kind, last = type(module), index == len(leaves) - 1
        relu_next = index + 1 < len(leaves) and type(leaves[index + 1]) is nn.ReLU
        if kind is nn.Flatten and module.start_dim == 1 and module.end_dim == -1:
            if image:
                layers.append(_FlattenImage())
                image = False
            continue  # the (n, 1, features) layout is already flat
        if input_rank > 2 and index == 0 and not image_input:
            return None  # a network that starts neither by flattening nor by a convolution
        if kind is nn.Conv2d and image:
            conv = _Conv.of(module, relu_next)
            if conv is None:
                return None
            layers.append(conv)
        elif kind is nn.Linear and not image:
            layers.append(_Linear(module, relu_next))
        elif kind is nn.ReLU:
            if index == 0 or type(leaves[index - 1]) not in (nn.Linear, nn.Conv2d):  # else fused into that layer
                layers.append(_RELU)
        elif kind is nn.Tanh:
            layers.append(_InPlace(np.tanh))
        elif kind is MaxOverActions and last and not image:
            layers.append(_MaxLast())
        elif not (kind is SqueezeLast and last and not image):  # the final reshape to (n,) squeezes
            return None
    if image:
        return None
    return NumpyNetwork(layers, image_input, MAX_CONV_BATCH if image_input else None)


def _bias_and_relu(out: np.ndarray, bias: np.ndarray | None, relu: bool) -> list[Call]:
    """The calls adding ``bias`` to ``out`` and then applying ReLU, in place (those that apply)."""
    calls: list[Call] = [] if bias is None else [partial(np.add, out, bias, out)]
    return calls + _RELU.bind(out)[0] if relu else calls


class _Linear:
    """``h @ W.T + b`` on a stack ``(n, 1, in)``; for one observation ``W @ h + b`` on its 1-D features, the
    matrix-vector product numpy's matmul makes for each one-row matrix of the stack (so both give the same values);
    then ReLU if ``relu``. ``W`` and ``b`` are views of the parameters, so in-place updates of the module are seen.

    :param module: the layer
    :param relu: whether a ReLU follows (fused)
    """

    def __init__(self, module: nn.Linear, relu: bool) -> None:
        self.weight = module.weight.detach().numpy()
        self.bias = None if module.bias is None else module.bias.detach().numpy()
        self.relu = relu

    def bind(self, hidden: np.ndarray) -> tuple[list[Call], np.ndarray]:
        out = np.empty((len(hidden), 1, len(self.weight)), np.float32)
        if len(hidden) == 1:  # 1-D views: the vector product, and no broadcasting over the stack
            hidden, target = hidden.reshape(-1), out.reshape(-1)
            product = partial(self.weight.dot, hidden, target)
        else:
            target = out
            product = partial(np.matmul, hidden, self.weight.T, out)
        return [product, *_bias_and_relu(target, self.bias, self.relu)], out


class _Conv:
    """A convolution on ``(n, h, w, c)`` as one matrix product per observation of its patches (im2col), then the
    bias and ReLU if ``relu``.

    The patches are copied in ``(kh, kw, c)`` order, contiguous runs of channel-last memory. A ``channels_last``
    weight ``(out, c, kh, kw)`` is stored in ``(out, kh, kw, c)`` order, so its matrix is a view of the parameter,
    as with the linear layers: in-place updates of the module are seen.

    :param module: the convolution, see :meth:`of`
    :param weight_t: its weight as a ``(kh * kw * c, out)`` view
    :param relu: whether a ReLU follows (fused)
    """

    def __init__(self, module: nn.Conv2d, weight_t: np.ndarray, relu: bool) -> None:
        self.kernel, self.stride, self.padding = module.kernel_size, module.stride, module.padding
        self.weight_t = weight_t
        self.bias = None if module.bias is None else module.bias.detach().numpy()
        self.relu = relu

    @classmethod
    def of(cls, module: nn.Conv2d, relu: bool) -> _Conv | None:
        """The layer of ``module``; ``None`` for dilated, grouped or non-zero-padded convolutions, and for a weight
        not in ``channels_last`` memory (its matrix would be a copy, which would not see updates).

        :param module: the convolution
        :param relu: whether a ReLU follows (fused)
        """
        if (module.groups != 1 or module.dilation != (1, 1) or module.padding_mode != "zeros"
                or isinstance(module.padding, str)):
            return None
        by_patch = module.weight.detach().numpy().transpose(0, 2, 3, 1)  # (out, kh, kw, c)
        if not by_patch.flags.c_contiguous:
            return None
        return cls(module, by_patch.reshape(len(by_patch), -1).T, relu)

    def bind(self, image: np.ndarray) -> tuple[list[Call], np.ndarray]:
        (kh, kw), (sh, sw), (ph, pw) = self.kernel, self.stride, self.padding
        n, height, width, channels = image.shape
        calls: list[Call] = []
        if ph or pw:  # the border stays zero, the inside is copied at each call
            padded = np.zeros((n, height + 2 * ph, width + 2 * pw, channels), np.float32)
            calls.append(partial(np.copyto, padded[:, ph:ph + height, pw:pw + width], image))
            image, height, width = padded, height + 2 * ph, width + 2 * pw
        out_h, out_w = (height - kh) // sh + 1, (width - kw) // sw + 1
        s_n, s_h, s_w, s_c = image.strides
        windows = as_strided(image, (n, out_h, out_w, kh, kw, channels), (s_n, s_h * sh, s_w * sw, s_h, s_w, s_c),
                             writeable=False)
        patches = np.empty((n, out_h * out_w, kh * kw * channels), np.float32)
        out = np.empty((n, out_h * out_w, self.weight_t.shape[1]), np.float32)
        calls.append(partial(np.copyto, patches.reshape(windows.shape), windows))
        # one observation: the product of the stack's one matrix (the same BLAS call), without the stack's loop
        stack, target = (patches[0], out[0]) if n == 1 else (patches, out)
        calls += [partial(np.matmul, stack, self.weight_t, target), *_bias_and_relu(target, self.bias, self.relu)]
        return calls, out.reshape(n, out_h, out_w, -1)


class _FlattenImage:
    """``(n, h, w, c)`` to ``(n, 1, c * h * w)`` in torch's channel-first order."""

    def bind(self, image: np.ndarray) -> tuple[list[Call], np.ndarray]:
        n, height, width, channels = image.shape
        out = np.empty((n, 1, channels * height * width), np.float32)
        return [partial(np.copyto, out.reshape(n, channels, height, width), image.transpose(0, 3, 1, 2))], out


class _InPlace:
    """An element-wise ufunc (ReLU as ``maximum(h, 0)``, ``tanh``) applied in place.

    :param ufunc: the function
    :param args: its arguments after the input
    """

    def __init__(self, ufunc: np.ufunc, *args: object) -> None:
        self.ufunc, self.args = ufunc, args

    def bind(self, hidden: np.ndarray) -> tuple[list[Call], np.ndarray]:
        return [partial(self.ufunc, hidden, *self.args, out=hidden)], hidden  # (maximum's positional out is deprecated)


_RELU = _InPlace(np.maximum, _ZERO)


class _MaxLast:
    """The maximum over the last axis (the MDDQN tail's max over actions)."""

    def bind(self, hidden: np.ndarray) -> tuple[list[Call], np.ndarray]:
        out = np.empty(hidden.shape[:-1], np.float32)
        return [partial(np.maximum.reduce, hidden, -1, None, out)], out
