"""Task distributions: seeded, splittable samplers over tasks that share an observation space.

``CoinRunLevels`` and ``minigrid_layouts`` are imported lazily so that ``import sb3_metashape`` needs neither procgen
nor minigrid; the maze distance potentials live in :mod:`sb3_metashape.shaping.potentials` and are re-exported here
lazily too.
"""

from typing import Any

from sb3_metashape.tasks.base import Task, TaskSampler, TaskSet
from sb3_metashape.tasks.cartpoles import CartPoles, ContinuousCartPoles
from sb3_metashape.tasks.distribution import TaskDistribution
from sb3_metashape.tasks.mazes import GridMazes

__all__ = [
    "Task",
    "TaskSampler",
    "TaskSet",
    "TaskDistribution",
    "CartPoles",
    "ContinuousCartPoles",
    "GridMazes",
    "manhattan_potential",
    "euclidean_potential",
    "CoinRunLevels",
    "minigrid_layouts",
]


def __getattr__(name: str) -> Any:
    if name == "CoinRunLevels":
        from sb3_metashape.tasks.coinrun import CoinRunLevels

        return CoinRunLevels
    if name == "minigrid_layouts":
        from sb3_metashape.tasks.minigrid import minigrid_layouts

        return minigrid_layouts
    if name in ("manhattan_potential", "euclidean_potential"):
        from sb3_metashape.shaping import potentials

        return getattr(potentials, name)
    raise AttributeError(f"module 'sb3_metashape.tasks' has no attribute {name!r}")
