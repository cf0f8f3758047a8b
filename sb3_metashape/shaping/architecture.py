"""A network as data: what a prior file stores instead of pickled modules, so that loading one runs no code.

:func:`describe_network` turns a module into a plain description (its class name, the keyword arguments that build
it again, and for ``Sequential`` its children); :func:`build_network` builds an untrained module from such a
description, and the prior file's state dict fills in the weights. Only the classes of a registry can be described
and built: ``Sequential``, the layers and activations of an MLP or a small CNN, SB3's ``FlattenExtractor`` and
``NatureCNN``, :class:`~sb3_metashape.common.extractors.MazeCNN` and MD3QN's value tails. Classes are matched exactly (a
subclass may change ``forward``); :func:`register_prior_module` adds one of your own.

.. code-block:: python

    network = nn.Sequential(nn.Linear(4, 32), nn.ReLU(), nn.Linear(32, 1))
    spec = describe_network(network)   # {"module": "Sequential", "children": [{"module": "Linear", ...}, ...]}
    rebuilt = build_network(spec)      # the same layers, freshly initialised
    rebuilt.load_state_dict(network.state_dict())

A description holds only ``None``, booleans, numbers, strings, lists, tuples, tensors and plain dicts, what
``torch.load(weights_only=True)`` reads back. Gymnasium ``Box`` and ``Discrete`` spaces (the argument of SB3's
features extractors) are written as such dicts by :func:`describe_space`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import FlattenExtractor, NatureCNN
from torch import nn

from sb3_metashape.common.extractors import MazeCNN
from sb3_metashape.common.modules import AppendFixedContext, MaxOverActions, SqueezeLast

__all__ = ["build_network", "build_space", "describe_network", "describe_space", "known_modules",
           "register_prior_module"]

Arguments = Callable[[nn.Module], dict[str, Any]]


@dataclass(frozen=True)
class _Entry:
    cls: type[nn.Module]
    names: tuple[str, ...]
    arguments: Arguments


_REGISTRY: dict[str, _Entry] = {}


def register_prior_module(cls: type[nn.Module], names: Sequence[str] = (), arguments: Arguments | None = None) -> None:
    """Let prior files hold modules of class ``cls`` (exactly that class, not its subclasses).

    Register the class before saving or loading a prior that holds one. The file stores the class by name, so the
    name must be unique among the registered classes.

    :param cls: the module class
    :param names: the keyword arguments of ``cls`` that a prior file gives, and the only ones it may give: a file
        cannot pass others (``device``, ``dtype``, ...)
    :param arguments: ``arguments(module)`` gives those arguments (a dict with the keys ``names``), so that
        ``cls(**arguments(module))`` builds an untrained module of the same shapes. Values may be ``None``, booleans,
        numbers, strings, lists, tuples, tensors or gymnasium ``Box`` / ``Discrete`` spaces. By default the
        module's attributes of those names
    :raises TypeError: ``cls`` is not a torch module class
    :raises ValueError: another class is registered under the same name
    """
    if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
        raise TypeError(f"register_prior_module takes a torch module class, got {cls!r}")
    name = cls.__name__
    known = _REGISTRY.get(name)
    if known is not None and known.cls is not cls:
        raise ValueError(f"a module class named {name!r} is registered already ({known.cls.__module__}.{name}); "
                         "prior files store classes by name, so rename one of them")
    names = tuple(names)
    _REGISTRY[name] = _Entry(cls, names, arguments or (lambda module: {key: getattr(module, key) for key in names}))


def known_modules() -> list[str]:
    """The names of the module classes that prior files can hold.

    :return: the names, sorted
    """
    return sorted(_REGISTRY)


def _known() -> str:
    return ", ".join(["Sequential", *known_modules()])


# --- spaces -----------------------------------------------------------------------------------------------------
def describe_space(space: spaces.Space) -> dict[str, Any]:
    """A ``Box`` or ``Discrete`` space as a plain dict (bounds as tensors).

    :param space: the space
    :return: its description
    :raises ValueError: another kind of space
    """
    if isinstance(space, spaces.Box):
        return {"space": "Box", "low": th.from_numpy(np.array(space.low)), "high": th.from_numpy(np.array(space.high)),
                "dtype": np.dtype(space.dtype).name}
    if isinstance(space, spaces.Discrete):
        return {"space": "Discrete", "n": int(space.n), "start": int(space.start), "dtype": np.dtype(space.dtype).name}
    raise ValueError(f"prior files hold Box and Discrete spaces, got {space!r}")


def build_space(description: dict[str, Any]) -> spaces.Space:
    """The space that :func:`describe_space` described.

    :param description: the description
    :return: the space
    :raises ValueError: not a description of a ``Box`` or ``Discrete`` space
    """
    kind = description.get("space") if isinstance(description, dict) else None
    if kind == "Box":
        low, high = description["low"], description["high"]
        if not (isinstance(low, th.Tensor) and isinstance(high, th.Tensor)):
            raise ValueError("the bounds of a Box space must be tensors")
        return spaces.Box(low=low.detach().cpu().numpy(), high=high.detach().cpu().numpy(), shape=tuple(low.shape),
                          dtype=np.dtype(str(description["dtype"])))
    if kind == "Discrete":
        return spaces.Discrete(int(description["n"]), start=int(description["start"]),
                               dtype=np.dtype(str(description["dtype"])))
    raise ValueError(f"not a space description: {description!r:.200}")


# --- networks ---------------------------------------------------------------------------------------------------
def _encode(value: Any, where: str) -> Any:
    if isinstance(value, th.Tensor):
        return value.detach().cpu()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return type(value)(_encode(item, where) for item in value)
    if isinstance(value, spaces.Space):
        return describe_space(value)
    raise ValueError(f"{where}: the value {value!r:.80} of type {type(value).__name__} cannot be stored in a prior "
                     "file (None, booleans, numbers, strings, lists, tuples, tensors and Box/Discrete spaces can)")


def _decode(value: Any) -> Any:
    if isinstance(value, dict):
        return build_space(value)
    if isinstance(value, (list, tuple)):
        return type(value)(_decode(item) for item in value)
    return value


def describe_network(module: nn.Module, where: str = "network") -> dict[str, Any]:
    """A plain description of ``module`` that :func:`build_network` builds again (without its weights).

    :param module: a module of the registry's classes, or a ``Sequential`` of them
    :param where: the module's name, for messages (children are named ``where.0``, ``where.1``, ...)
    :return: the description
    :raises ValueError: a module whose class is not in the registry (named by its path), forward hooks, or arguments
        that a prior file cannot hold
    """
    if type(module) is nn.Sequential:
        if module._forward_hooks or module._forward_pre_hooks:
            raise ValueError(f"{where} has forward hooks, which a prior file cannot hold")
        return {"module": "Sequential",
                "children": [describe_network(child, f"{where}.{name}") for name, child in module.named_children()]}
    entry = _REGISTRY.get(type(module).__name__)
    if entry is None or entry.cls is not type(module):
        raise ValueError(
            f"{where} is a {type(module).__module__}.{type(module).__qualname__}, which prior files cannot hold: they "
            f"store networks as data and build them from known classes ({_known()}). Register your class with "
            "sb3_metashape.shaping.register_prior_module"
        )
    if any(part._forward_hooks or part._forward_pre_hooks for part in module.modules()):
        raise ValueError(f"{where} has forward hooks, which a prior file cannot hold")
    arguments = entry.arguments(module)
    if set(arguments) != set(entry.names):
        raise ValueError(f"{where}: the arguments of {entry.cls.__name__} give {sorted(arguments)}, registered as "
                         f"{sorted(entry.names)}")
    return {"module": type(module).__name__,
            "arguments": {key: _encode(value, f"{where}, argument {key}") for key, value in arguments.items()}}


def build_network(description: dict[str, Any]) -> nn.Module:
    """An untrained module of the architecture that :func:`describe_network` described.

    :param description: the description
    :return: the module
    :raises ValueError: a class outside the registry, arguments it was not registered with, or a description that
        does not build
    """
    if not isinstance(description, dict) or not isinstance(description.get("module"), str):
        raise ValueError(f"not a network description: {description!r:.200}")
    name = description["module"]
    if name == "Sequential":
        children = description.get("children")
        if not isinstance(children, list):
            raise ValueError("a Sequential description needs a list of children")
        return nn.Sequential(*(build_network(child) for child in children))
    entry = _REGISTRY.get(name)
    if entry is None:
        raise ValueError(f"module class {name!r} is not known here (known: {_known()}): if it is your own, "
                         "register it with sb3_metashape.shaping.register_prior_module first")
    arguments = description.get("arguments")
    if not isinstance(arguments, dict):
        raise ValueError(f"the arguments of {name} must be a dict")
    unknown = sorted(set(arguments) - set(entry.names), key=str)
    if unknown:
        raise ValueError(f"{name} takes the arguments {list(entry.names)} from a prior file, not {unknown}")
    try:
        return entry.cls(**{key: _decode(value) for key, value in arguments.items()})
    except Exception as exc:  # a constructor raises what it likes on arguments it does not take
        raise ValueError(f"{name}({', '.join(arguments)}) does not build: {exc}") from exc


def _conv2d(module: nn.Conv2d) -> dict[str, Any]:
    return {"in_channels": module.in_channels, "out_channels": module.out_channels, "kernel_size": module.kernel_size,
            "stride": module.stride, "padding": module.padding, "dilation": module.dilation, "groups": module.groups,
            "bias": module.bias is not None, "padding_mode": module.padding_mode}


_EXTRACTOR = ("observation_space", "features_dim", "normalized_image")
# SB3's extractors check the space's dtype and bounds when built; the network's space passed that check already
for _cls, _names, _arguments in [
    (nn.Linear, ("in_features", "out_features", "bias"),
     lambda m: {"in_features": m.in_features, "out_features": m.out_features, "bias": m.bias is not None}),
    (nn.Conv2d, ("in_channels", "out_channels", "kernel_size", "stride", "padding", "dilation", "groups", "bias",
                 "padding_mode"), _conv2d),
    (nn.Flatten, ("start_dim", "end_dim"), None),
    (nn.Identity, (), None),
    (nn.ReLU, ("inplace",), None),
    (nn.Tanh, (), None),
    (nn.Sigmoid, (), None),
    (nn.SiLU, ("inplace",), None),
    (nn.GELU, ("approximate",), None),
    (nn.ELU, ("alpha", "inplace"), None),
    (nn.LeakyReLU, ("negative_slope", "inplace"), None),
    (FlattenExtractor, ("observation_space",), lambda m: {"observation_space": m._observation_space}),
    (NatureCNN, _EXTRACTOR, lambda m: {"observation_space": m._observation_space, "features_dim": m.features_dim,
                                       "normalized_image": True}),
    (MazeCNN, (*_EXTRACTOR, "channels"),
     lambda m: {"observation_space": m._observation_space, "features_dim": m.features_dim, "normalized_image": True,
                "channels": [layer.out_channels for layer in m.cnn if isinstance(layer, nn.Conv2d)]}),
    (SqueezeLast, (), None),
    (MaxOverActions, (), None),
    (AppendFixedContext, ("context",), lambda m: {"context": th.zeros_like(m.context)}),
]:
    register_prior_module(_cls, _names, _arguments)
