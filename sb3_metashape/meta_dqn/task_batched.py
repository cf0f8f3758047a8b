"""An MD3QN network applied with one parameter set per task, batched over tasks with plain batched tensor ops.

``task_batched_q(q_net, params, obs)`` computes, for stacked parameters ``params[name]`` of shape ``(K, *shape)``
and observations ``obs`` of shape ``(K, B, *obs_shape)``, the Q-values ``(K, B, n_actions)`` that
``functional_call(q_net, params_k, obs_k)`` gives for each task ``k``. Linear layers become ``baddbmm`` and
convolutions one grouped convolution, so that the eq. 8/9 meta-gradient is a single small autograd graph. On one
CPU thread that is about 2x faster than ``torch.func.vmap`` for the CartPole MLP, where vmap's per-operator
dispatch dominates (``benchmarks/meta_gradient_forms.py``). For CNNs it is no faster than vmap, so ``MetaDQN`` uses
it for the MLPs that :mod:`~sb3_metashape.meta_dqn.analytic_maml` does not cover.

It covers the layers SB3's and this package's networks are built of (``Linear``, ``Conv2d``, ``Flatten``,
``Sequential``, parameter-free activations, ``FlattenExtractor``, ``NatureCNN``, ``MazeCNN``);
:func:`supports_task_batching` says whether a network is covered.
"""

from __future__ import annotations

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import FlattenExtractor, NatureCNN
from torch import nn

from sb3_metashape.common.extractors import MazeCNN
from sb3_metashape.meta_dqn.policies import MD3QNetwork, dueling_q

__all__ = ["task_batched_q", "task_batched_forward", "supports_task_batching"]

Params = dict[str, th.Tensor]

#: parameter-free modules that act elementwise, hence on any leading dims
_ELEMENTWISE = (nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.SiLU, nn.GELU, nn.Sigmoid, nn.Identity)
#: extractors whose ``forward`` is ``linear(cnn(x))``
_CNN_EXTRACTORS = (NatureCNN, MazeCNN)


def supports_task_batching(module: nn.Module) -> bool:
    """Whether :func:`task_batched_q` (for an :class:`MD3QNetwork`) or its layer walk covers ``module``."""
    if isinstance(module, MD3QNetwork):
        heads = [module.value_head, module.advantage_head] if module.dueling else [module.q_head]
        return all(map(supports_task_batching, [module.features_extractor, module.trunk, *heads]))
    if isinstance(module, _CNN_EXTRACTORS):
        return supports_task_batching(module.cnn) and supports_task_batching(module.linear)
    if isinstance(module, nn.Sequential):
        return all(map(supports_task_batching, module))
    if isinstance(module, nn.Flatten):
        return module.start_dim >= 1 and module.end_dim == -1
    if isinstance(module, nn.Conv2d):
        return module.padding_mode == "zeros" and not isinstance(module.padding, str)
    return isinstance(module, (nn.Linear, FlattenExtractor, *_ELEMENTWISE))


def _linear(params: Params, prefix: str, x: th.Tensor) -> th.Tensor:
    """``x W_k^T + b_k`` for inputs ``(K, B, in)`` and one weight ``(K, out, in)`` (bias ``(K, out)``) per task."""
    weight, bias = params[prefix + "weight"], params.get(prefix + "bias")
    if bias is None:
        return th.bmm(x, weight.transpose(1, 2))
    return th.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))


def _conv2d(conv: nn.Conv2d, params: Params, prefix: str, x: th.Tensor) -> th.Tensor:
    """K tasks' convolutions as one grouped convolution over the channels of all tasks."""
    k, b = x.shape[:2]
    weight = params[prefix + "weight"]  # (K, out, in / groups, kh, kw)
    bias = params.get(prefix + "bias")
    merged = x.transpose(0, 1).reshape(b, k * x.shape[2], *x.shape[3:])
    out = F.conv2d(merged, weight.reshape(-1, *weight.shape[2:]), None if bias is None else bias.reshape(-1),
                   conv.stride, conv.padding, conv.dilation, conv.groups * k)
    return out.view(b, k, -1, *out.shape[2:]).transpose(0, 1)


def task_batched_forward(module: nn.Module, params: Params, prefix: str, x: th.Tensor) -> th.Tensor:
    """``module`` on ``x`` of shape ``(K, B, ...)`` with task ``k``'s parameters ``params[prefix + name][k]``: what
    ``functional_call(module, params_k, x[k])`` gives for each ``k``, for the layers :func:`supports_task_batching`
    covers.

    :param module: the layers (their structure only)
    :param params: parameters stacked over tasks, by their name in the enclosing module
    :param prefix: the name of ``module`` in the enclosing module, with a trailing dot (``""`` at the top)
    :param x: inputs ``(K, B, *input_shape)``
    :raises TypeError: a layer that is not covered
    """
    if isinstance(module, nn.Linear):
        return _linear(params, prefix, x)
    if isinstance(module, nn.Conv2d):
        return _conv2d(module, params, prefix, x)
    if isinstance(module, nn.Sequential):
        for name, child in module.named_children():
            x = task_batched_forward(child, params, f"{prefix}{name}.", x)
        return x
    if isinstance(module, _CNN_EXTRACTORS):
        x = task_batched_forward(module.cnn, params, prefix + "cnn.", x)
        return task_batched_forward(module.linear, params, prefix + "linear.", x)
    if isinstance(module, FlattenExtractor):
        return x.flatten(start_dim=2)
    if isinstance(module, nn.Flatten):
        return x.flatten(start_dim=module.start_dim + 1)
    if isinstance(module, _ELEMENTWISE):
        return module(x)
    raise TypeError(f"{type(module).__name__} is not covered by task batching (see supports_task_batching)")


def task_batched_q(q_net: MD3QNetwork, params: Params, obs: th.Tensor) -> th.Tensor:
    """Q-values ``(K, B, n_actions)`` of ``q_net`` with task ``k``'s parameters ``params[name][k]`` on ``obs[k]``.

    :param q_net: the network (its structure and preprocessing; its own parameters are not used)
    :param params: every parameter of ``q_net`` by name, stacked over tasks: shape ``(K, *param.shape)``
    :param obs: observations ``(K, B, *obs_shape)``
    """
    x = preprocess_obs(obs, q_net.observation_space, q_net.normalize_images)
    features = task_batched_forward(q_net.features_extractor, params, "features_extractor.", x)
    latent = task_batched_forward(q_net.trunk, params, "trunk.", features)
    if not q_net.dueling:
        return _linear(params, "q_head.", latent)
    value = _linear(params, "value_head.", latent).squeeze(-1)
    return dueling_q(value, _linear(params, "advantage_head.", latent))
