"""The small modules that MD3QN's prior value nets are assembled from (:meth:`MD3QNetwork.prior_modules
<sb3_metashape.meta_dqn.policies.MD3QNetwork.prior_modules>`): the tails that turn a head's output into one value
per observation, and the fixed task variable of a context-conditioned network."""

from __future__ import annotations

import torch as th
from torch import nn

__all__ = ["AppendFixedContext", "MaxOverActions", "SqueezeLast"]


class MaxOverActions(nn.Module):
    """``x -> max over the last dim``: turns a Q head into the MDDQN potential ``V = max_a Q``."""

    def forward(self, x: th.Tensor) -> th.Tensor:
        return x.max(dim=-1).values


class SqueezeLast(nn.Module):
    """``(n, 1) -> (n,)``."""

    def forward(self, x: th.Tensor) -> th.Tensor:
        return x.squeeze(-1)


class AppendFixedContext(nn.Module):
    """``features -> [features, z]`` with one fixed ``z`` for every row (the potential of a context-free prior).

    :param context: the fixed task variable, shape ``(latent_dim,)``
    """

    def __init__(self, context: th.Tensor) -> None:
        super().__init__()
        self.register_buffer("context", context.detach().clone())

    def forward(self, features: th.Tensor) -> th.Tensor:
        return th.cat([features, self.context.expand(len(features), -1)], dim=-1)
