"""Small networks (``Conv2d``, ``Linear``, ``ReLU``, ``Tanh``, flattening and the V-head tails) evaluated by numpy.

A :class:`~sb3_metashape.Prior` with such networks evaluates them this way on the CPU. For one observation per step
numpy's per-call cost is far below torch's, which is most of what shaping costs: a CartPole MLP prior takes about
5 µs (:meth:`NumpyNetwork.one`, one matrix-vector product per layer; 9 µs as a batch of one), a NatureCNN prior on a
64x64 frame 222-258 µs against 431-665 µs in torch (``benchmarks/shaping_overhead.py``).

Every product is a stack of one matrix product per observation (numpy's ``matmul`` on an ``(n, rows, features)``
stack calls BLAS once per observation), so a value never depends on the batch it is evaluated in. That re-reads
the weights once per observation: for networks with convolutions torch's batched kernels win from about 5
observations on (NatureCNN on 64x64 frames), so :attr:`NumpyNetwork.max_batch` caps the batches numpy takes.

Two layouts flow between the layers: images as ``(n, height, width, channels)`` float32 (channel-last, so that a
convolution's patches are copied in long contiguous runs) and flat features as ``(n, 1, features)``. All weights
are views of the parameters (convolutions need them in ``channels_last`` memory), so in-place updates of the
modules are seen; a parameter given a new tensor (``p.data = ...``) is not, and needs the network compiled again.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
from numpy.lib.stride_tricks import as_strided
from stable_baselines3.common.torch_layers import FlattenExtractor, NatureCNN
from torch import nn

from sb3_metashape.extractors import MazeCNN
from sb3_metashape.policies import MaxOverActions, SqueezeLast

__all__ = ["NumpyLayer", "NumpyNetwork", "numpy_network"]

#: one layer: an image batch ``(n, h, w, c)`` or a flat batch ``(n, 1, features)`` to the next
NumpyLayer = Callable[[np.ndarray], np.ndarray]

#: the largest batch a network with convolutions is evaluated on by numpy (torch's batched kernels are faster beyond:
#: 662 against 709 µs for 4 NatureCNN frames, 938 against 798 µs for 6, on one CPU thread)
MAX_CONV_BATCH = 4

#: containers whose ``forward`` applies their children in order (types matched exactly: a subclass may override it)
_CONTAINERS = (nn.Sequential, FlattenExtractor, NatureCNN, MazeCNN)


class NumpyNetwork:
    """A network compiled to numpy layers by :func:`numpy_network`.

    :param layers: the layers, applied in order
    :param image_input: whether the first layer is a convolution (input taken to the channel-last image layout) or
        not (input flattened)
    :param max_batch: the largest batch to evaluate by numpy (``None``: any), see :meth:`takes`
    :param vector_layers: the same layers on one flat observation as a 1-D vector (``None`` for image input), see
        :meth:`one`
    """

    def __init__(self, layers: list[NumpyLayer], image_input: bool, max_batch: int | None = None,
                 vector_layers: list[NumpyLayer] | None = None) -> None:
        self.layers = layers
        self.image_input = image_input
        self.max_batch = max_batch
        self.vector_layers = vector_layers

    def takes(self, batch_size: int) -> bool:
        """Whether numpy should evaluate a batch of ``batch_size`` observations (else the torch modules are faster).

        :param batch_size: number of observations
        """
        return self.max_batch is None or batch_size <= self.max_batch

    def __call__(self, observations: np.ndarray, scale: float | None = None) -> np.ndarray:
        """Values of a batch in the network's input layout (channel-first for images), as float32 ``(n, outputs)``.

        :param observations: the batch, shape ``(n, *input_shape)``
        :param scale: divide the float32 input by this first (SB3's image normalisation), if given
        """
        n = len(observations)
        if self.image_input:  # (n, c, h, w) -> (n, h, w, c): a view of channel-last frames, so one plain copy
            hidden = np.ascontiguousarray(observations.transpose(0, 2, 3, 1), dtype=np.float32)
        else:
            hidden = np.ascontiguousarray(observations, dtype=np.float32).reshape(n, 1, -1)
        if scale is not None:
            hidden = hidden / np.float32(scale)  # as preprocess_obs: float32 / 255
        for layer in self.layers:
            hidden = layer(hidden)
        return hidden.reshape(n, -1)

    def one(self, observation: np.ndarray, scale: float | None = None) -> np.ndarray:
        """Outputs of one observation of a network without convolutions, as float32 ``(outputs,)``: the row of
        ``self(observation[None])``, bit for bit, at half its cost (a matrix-vector product per layer is the BLAS
        call that the stack of one-row products makes, without the stack's per-call overhead).

        :param observation: one observation, any shape (it is flattened)
        :param scale: as in :meth:`__call__`
        :raises ValueError: the network has convolutions (:attr:`vector_layers` is ``None``)
        """
        if self.vector_layers is None:
            raise ValueError("one() evaluates networks without convolutions; call the network on a batch")
        hidden = np.asarray(observation, dtype=np.float32).reshape(-1)
        if scale is not None:
            hidden = hidden / np.float32(scale)
        for layer in self.vector_layers:
            hidden = layer(hidden)
        return hidden.reshape(-1)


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

    Supported: ``Conv2d`` (zero padding, no dilation or groups) on channel-first image input, ``Flatten()`` (first,
    after the convolutions, or anywhere on flat features), ``Linear``, ``ReLU``, ``Tanh``, in ``Sequential``, SB3's
    ``FlattenExtractor`` and ``NatureCNN`` and :class:`~sb3_metashape.extractors.MazeCNN`, and last the value tails
    of :meth:`~sb3_metashape.policies.MD3QNetwork.prior_modules`. Types are matched exactly, so a subclass with its
    own ``forward`` goes to torch.

    :param modules: the modules, applied in order
    :param input_rank: rank of the network's input batch (2 for flat observations, 4 for images)
    """
    leaves = _leaves(modules)
    if not leaves:
        return None
    image_input = type(leaves[0]) is nn.Conv2d
    if image_input and input_rank != 4:
        return None
    image = image_input  # the current layout
    layers: list[NumpyLayer] = []
    vector_linear: dict[NumpyLayer, NumpyLayer] = {}  # the linear layers on one observation's vector (flat networks)
    for index, module in enumerate(leaves):
        kind, last = type(module), index == len(leaves) - 1
        relu_next = index + 1 < len(leaves) and type(leaves[index + 1]) is nn.ReLU
        if kind is nn.Flatten and module.start_dim == 1 and module.end_dim == -1:
            if image:
                layers.append(_numpy_flatten_image)
                image = False
            continue  # the (n, 1, features) layout is already flat
        if input_rank > 2 and index == 0 and not image_input:
            return None  # a network that starts neither by flattening nor by a convolution
        if kind is nn.Conv2d and image:
            conv = _numpy_conv(module, relu_next)
            if conv is None:
                return None
            layers.append(conv)
        elif kind is nn.Linear and not image:
            layers.append(_numpy_linear(module, relu_next))
            vector_linear[layers[-1]] = _numpy_linear(module, relu_next, vector=True)
        elif kind is nn.ReLU:
            if index == 0 or type(leaves[index - 1]) not in (nn.Linear, nn.Conv2d):  # else fused into that layer
                layers.append(_numpy_relu)
        elif kind is nn.Tanh:
            layers.append(np.tanh)
        elif kind is MaxOverActions and last and not image:
            layers.append(_numpy_max_last)
        elif not (kind is SqueezeLast and last and not image):  # the final reshape to (n,) squeezes
            return None
    if image:
        return None
    if image_input:
        return NumpyNetwork(layers, image_input, MAX_CONV_BATCH)
    # element-wise and last-axis layers take one observation's vector as they are
    return NumpyNetwork(layers, image_input, None, [vector_linear.get(layer, layer) for layer in layers])


def _numpy_linear(module: nn.Linear, relu: bool = False, vector: bool = False) -> NumpyLayer:
    """``h @ W.T + b`` on a stack ``(n, 1, in)``, or (``vector``) ``W @ h + b`` on one observation's 1-D features, the
    matrix-vector product numpy's matmul makes for each one-row matrix of the stack (so both give the same values);
    then ReLU, in place, if ``relu``. ``W`` and ``b`` are views of the parameters, so in-place updates of the module
    are seen."""
    weight = module.weight.detach().numpy()
    product = weight.dot if vector else weight.T.__rmatmul__  # bound methods: no Python frame per call
    bias = None if module.bias is None else module.bias.detach().numpy()

    def linear(hidden: np.ndarray) -> np.ndarray:
        out = product(hidden)
        if bias is not None:
            out += bias
        if relu:
            np.maximum(out, _ZERO, out=out)
        return out

    return linear


def _numpy_conv(module: nn.Conv2d, relu: bool = False) -> NumpyLayer | None:
    """A convolution on ``(n, h, w, c)`` as one matrix product per observation of its patches (im2col), then the
    bias (and ReLU, in place, if ``relu``); ``None`` for dilated, grouped or non-zero-padded convolutions, and for a
    weight not in ``channels_last`` memory.

    The patches are copied in ``(kh, kw, c)`` order, contiguous runs of channel-last memory. A ``channels_last``
    weight ``(out, c, kh, kw)`` is stored in ``(out, kh, kw, c)`` order, so its matrix is a view of the parameter,
    as with the linear layers: in-place updates of the module are seen.
    """
    if (module.groups != 1 or module.dilation != (1, 1) or module.padding_mode != "zeros"
            or isinstance(module.padding, str)):
        return None
    (kh, kw), (sh, sw), (ph, pw) = module.kernel_size, module.stride, module.padding
    by_patch = module.weight.detach().numpy().transpose(0, 2, 3, 1)  # (out, kh, kw, c)
    if not by_patch.flags.c_contiguous:
        return None  # reshaping would copy, and the copy would not see updates
    weight_t = by_patch.reshape(len(by_patch), -1).T  # (kh * kw * c, out), a view
    bias = None if module.bias is None else module.bias.detach().numpy()

    def conv(image: np.ndarray) -> np.ndarray:
        n, height, width, channels = image.shape
        if ph or pw:
            padded = np.zeros((n, height + 2 * ph, width + 2 * pw, channels), np.float32)
            padded[:, ph:ph + height, pw:pw + width] = image
            image, height, width = padded, height + 2 * ph, width + 2 * pw
        out_h, out_w = (height - kh) // sh + 1, (width - kw) // sw + 1
        s_n, s_h, s_w, s_c = image.strides
        patches = as_strided(image, (n, out_h, out_w, kh, kw, channels), (s_n, s_h * sh, s_w * sw, s_h, s_w, s_c))
        out = np.matmul(patches.reshape(n, out_h * out_w, kh * kw * channels), weight_t)
        if bias is not None:
            out += bias
        if relu:
            np.maximum(out, _ZERO, out=out)
        return out.reshape(n, out_h, out_w, -1)

    return conv


def _numpy_flatten_image(image: np.ndarray) -> np.ndarray:
    """``(n, h, w, c)`` to ``(n, 1, c * h * w)`` in torch's channel-first order."""
    return np.ascontiguousarray(image.transpose(0, 3, 1, 2)).reshape(len(image), 1, -1)


_ZERO = np.float32(0.0)


def _numpy_relu(hidden: np.ndarray) -> np.ndarray:
    return np.maximum(hidden, _ZERO)


def _numpy_max_last(hidden: np.ndarray) -> np.ndarray:
    return hidden.max(axis=-1)
