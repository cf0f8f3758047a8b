"""MiniGrid layouts as a task distribution (``pip install "sb3-metashape[minigrid]"``).

Task ``k`` of :func:`minigrid_layouts` is the layout that a MiniGrid env generates for the reset seed ``k``, kept
for every episode. It is a :class:`~sb3_metashape.tasks.TaskDistribution` built from MiniGrid's own wrappers:

* ``ReseedWrapper(seeds=[k])``: every reset regenerates layout ``k``;
* ``FullyObsWrapper`` and ``ImgObsWrapper``: the observation is the whole grid's ``(width, height, 3)`` encoding
  (object, colour, state per cell), without the mission string, so a potential is a function of the state;
* ``MoveActionWrapper`` (with ``move_actions=True``): actions 0-3 move right, down, left and up, as in GridMazes;
  the env's own actions are cut to turn-and-forward first, so the wrapper adds no pickup, drop, toggle or done;
* gymnasium's ``TransformReward`` (with ``goal_reward=True``): 1 on reaching the goal, as in GridMazes, instead of
  MiniGrid's ``1 - 0.9 * steps / max_steps``, which depends on the time taken and not only on the state, so that
  no potential (``V*`` included) can express it.

Seeds that give the same grid are the same task, so splits hold distinct layouts: ``MiniGrid-SimpleCrossingS9N1-v0``
holds 42, ``MiniGrid-SimpleCrossingS9N2-v0`` a few hundred.
"""

from __future__ import annotations

import hashlib
from functools import partial
from typing import Any

import gymnasium as gym
import minigrid  # noqa: F401  (registers the MiniGrid envs)
import numpy as np
from gymnasium.wrappers import TransformReward
from minigrid.core.constants import OBJECT_TO_IDX
from minigrid.wrappers import FullyObsWrapper, ImgObsWrapper, MoveActionWrapper, ReseedWrapper

from sb3_metashape.common.extractors import MazeCNN
from sb3_metashape.tasks.base import Task
from sb3_metashape.tasks.distribution import TaskDistribution
from sb3_metashape.tasks.mazes import goal_distances

__all__ = ["minigrid_layouts", "layout_params", "reached_goal", "make_layout_env", "first_grid", "layout_key",
           "LayoutOraclePotential", "MINIGRID_POLICY_KWARGS"]

#: GridMazes' small MazeCNN (two 16-channel convolutions, 64 features: a second-order meta-update stays cheap on a
#: CPU) on the raw cell encodings, which are small integers (object, colour, state), not pixels: no division by 255
MINIGRID_POLICY_KWARGS: dict[str, Any] = {"features_extractor_class": MazeCNN,
                                          "features_extractor_kwargs": {"channels": (16, 16), "features_dim": 64},
                                          "normalize_images": False}


def layout_params(env_id: str, move_actions: bool, index: int, *, goal_reward: bool = True,
                  max_steps: int | None = None) -> dict[str, Any]:
    """The parameters of layout ``index`` (a module-level function, so that the distribution pickles).

    :param env_id: the MiniGrid env id
    :param move_actions: whether the env takes absolute moves
    :param index: the task index, the reset seed of the layout
    :param goal_reward: whether the reward is 1 on reaching the goal (else MiniGrid's own)
    :param max_steps: MiniGrid's own time limit (``None``: the env's default)
    """
    return {"env_id": env_id, "seed": index, "move_actions": bool(move_actions), "goal_reward": bool(goal_reward),
            "max_steps": max_steps}


def reached_goal(reward: float) -> float:
    """1 for MiniGrid's reward on reaching the goal (positive), 0 for any other step's (0).

    :param reward: MiniGrid's reward of one step
    """
    return float(reward > 0)


def make_layout_env(params: dict[str, Any]) -> gym.Env:
    """The env of one layout.

    :param params: ``env_id``, ``seed``, ``move_actions``, ``goal_reward`` and ``max_steps`` (:func:`layout_params`)
    """
    env = gym.make(params["env_id"], **({} if params["max_steps"] is None else {"max_steps": params["max_steps"]}))
    if params["move_actions"]:
        # the turn-and-forward actions only (as MiniGrid's Dynamic-Obstacles does), so that MoveActionWrapper gives
        # the four moves and none of the pickup, drop, toggle and done that a layout without objects ignores
        env.unwrapped.action_space = gym.spaces.Discrete(int(env.unwrapped.actions.forward) + 1)
        env = MoveActionWrapper(env)
    env = ImgObsWrapper(FullyObsWrapper(ReseedWrapper(env, seeds=[params["seed"]])))
    return TransformReward(env, reached_goal) if params["goal_reward"] else env


def first_grid(params: dict[str, Any]) -> np.ndarray:
    """The layout's first fully observed grid, ``(width, height, 3)`` cell encodings.

    :param params: the layout's parameters (:func:`layout_params`)
    """
    env = make_layout_env(params)
    try:
        grid, _ = env.reset()
    finally:
        env.close()
    return grid


def layout_key(params: dict[str, Any]) -> str:
    """The layout's name: a digest of its env id and first grid (equal grids, equal keys).

    :param params: the layout's parameters (:func:`layout_params`)
    """
    return f"{params['env_id']}/{hashlib.sha256(first_grid(params).tobytes()).hexdigest()[:16]}"


def minigrid_layouts(env_id: str = "MiniGrid-SimpleCrossingS9N1-v0", move_actions: bool = True,
                     gamma: float = 0.99, goal_reward: bool = True, max_steps: int | None = None) -> TaskDistribution:
    """The layouts of a MiniGrid env as a task distribution (task ``k``: reset seed ``k``).

    .. code-block:: python

        from sb3_metashape import MetaDQN
        from sb3_metashape.tasks import minigrid_layouts

        layouts = minigrid_layouts("MiniGrid-SimpleCrossingS9N2-v0", max_steps=100)
        train, test = layouts.split(100, 8, seed=0)
        model = MetaDQN("CnnPolicy", train, policy_kwargs=layouts.policy_kwargs).learn(20_000)

    :param env_id: a registered MiniGrid env id whose layout depends on the reset seed
    :param move_actions: absolute moves (``MoveActionWrapper``) instead of MiniGrid's turn-and-forward actions
    :param gamma: the discount factor
    :param goal_reward: reward 1 on reaching the goal, a function of the state (``TransformReward``), instead of
        MiniGrid's ``1 - 0.9 * steps / max_steps``
    :param max_steps: MiniGrid's own time limit: an episode is truncated after this many steps (``None``: the env's
        default, ``4 * size ** 2`` for the crossings)
    :return: a :class:`~sb3_metashape.tasks.TaskDistribution` named ``"minigrid-<env_id>"``; its ``policy_kwargs``
        are :data:`MINIGRID_POLICY_KWARGS`
    """
    if not env_id.startswith("MiniGrid-") or env_id not in gym.registry:
        known = sorted(e for e in gym.registry if e.startswith("MiniGrid-"))
        raise ValueError(f"{env_id!r} is not a registered MiniGrid env; known: {known}")
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1):
        raise ValueError(f"max_steps must be a positive int or None, got {max_steps!r}")

    return TaskDistribution(
        f"minigrid-{env_id}", partial(layout_params, env_id, move_actions, goal_reward=goal_reward,
                                      max_steps=max_steps),
        make_layout_env, gamma=gamma, task_key=layout_key, policy_kwargs=MINIGRID_POLICY_KWARGS,
    )


#: the objects of the layouts whose distances :class:`LayoutOraclePotential` knows
_ORACLE_OBJECTS = ("empty", "wall", "lava", "goal", "agent")


class LayoutOraclePotential:
    """ORACLE shaping on a layout: ``Phi = gamma ** (d - 1)`` at the agent's cell, with ``d`` its BFS distance to the
    goal in moves through cells that are neither wall nor lava (0 where the goal cannot be reached).

    This is ``V*`` of the layout with a reward of 1 at the goal (``goal_reward=True``, the default). MiniGrid's own
    reward, ``1 - 0.9 * steps / max_steps``, depends on the time and not only on the state: no potential is its
    ``V*``.

    :param task: a task of :func:`minigrid_layouts` with ``move_actions``, on a square grid of empty cells, walls,
        lava, one goal and the agent
    :raises ValueError: any other task, whose distances moves alone do not give
    """

    def __init__(self, task: Task) -> None:
        if not task.params.get("move_actions"):
            raise ValueError(f"the oracle counts moves: {task.task_id} needs move_actions=True")
        objects = first_grid(task.params)[..., 0]
        if objects.shape[0] != objects.shape[1]:
            raise ValueError(f"the oracle takes square grids, {task.task_id} is {objects.shape[0]}x{objects.shape[1]}")
        others = sorted(set(np.unique(objects).tolist()) - {OBJECT_TO_IDX[name] for name in _ORACLE_OBJECTS})
        if others:
            names = {index: name for name, index in OBJECT_TO_IDX.items()}
            raise ValueError(f"the oracle knows {_ORACLE_OBJECTS}, {task.task_id} also holds "
                             f"{[names[i] for i in others]}")
        goal = np.argwhere(objects == OBJECT_TO_IDX["goal"])
        if len(goal) != 1:
            raise ValueError(f"the oracle needs one goal cell, {task.task_id} has {len(goal)}")
        blocked = np.isin(objects, (OBJECT_TO_IDX["wall"], OBJECT_TO_IDX["lava"]))
        distances = goal_distances(blocked, (int(goal[0][0]), int(goal[0][1])))
        self.values = np.where(distances > 0, task.distribution.gamma ** (distances - 1.0), 0.0)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        """``Phi`` of a batch of the layout's observations, ``(n, width, height, 3)``, at the agent's cell.

        :param observations: fully observed grids of the layout
        :return: ``n`` potentials
        """
        agent = np.asarray(observations)[..., 0] == OBJECT_TO_IDX["agent"]
        return self.values.reshape(-1)[agent.reshape(len(agent), -1).argmax(axis=1)]
