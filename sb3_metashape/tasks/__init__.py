"""Task distributions: seeded, splittable samplers over tasks that share an observation space.

``CoinRunLevels`` is imported lazily so that ``import sb3_metashape`` does not need procgen.
"""

from typing import Any

from sb3_metashape.tasks.base import Task, TaskSampler, TaskSet
from sb3_metashape.tasks.cartpoles import CartPoles, ContinuousCartPoles
from sb3_metashape.tasks.mazes import GridMazes, euclidean_potential, manhattan_potential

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
    raise AttributeError(f"module 'sb3_metashape.tasks' has no attribute {name!r}")
