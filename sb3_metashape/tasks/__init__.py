"""Task distributions: seeded, splittable samplers over tasks that share an observation space.

``CoinRunLevels`` is imported lazily so that ``import sb3_metashape`` does not need procgen; the maze distance
potentials live in :mod:`sb3_metashape.shaping.potentials` and are re-exported here lazily too.
"""

from typing import Any

from sb3_metashape.tasks.base import Task, TaskSampler, TaskSet
from sb3_metashape.tasks.cartpoles import CartPoles, ContinuousCartPoles
from sb3_metashape.tasks.mazes import GridMazes

__all__ = [
    "Task",
    "TaskSampler",
    "TaskSet",
    "CartPoles",
    "ContinuousCartPoles",
    "GridMazes",
    "manhattan_potential",
    "euclidean_potential",
    "CoinRunLevels",
]


def __getattr__(name: str) -> Any:
    if name == "CoinRunLevels":
        from sb3_metashape.tasks.coinrun import CoinRunLevels

        return CoinRunLevels
    if name in ("manhattan_potential", "euclidean_potential"):
        from sb3_metashape.shaping import potentials

        return getattr(potentials, name)
    raise AttributeError(f"module 'sb3_metashape.tasks' has no attribute {name!r}")
