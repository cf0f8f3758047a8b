"""GridMazes: pixel grid mazes with random start, goal and walls (paper sections 5.1, 5.2 and 5.4).

A map is a ``size x size`` grid of walls with a fixed start cell S and goal cell G. Each episode starts at S; the
four actions move the agent one cell (0 up, 1 right, 2 down, 3 left), a move into a wall or off the grid leaves it
in place. Reaching G gives reward +1 and ends the episode (``terminated``); every other step gives 0, and an
episode is truncated after ``max_episode_steps`` steps.

The observation is a channel-last ``uint8`` image of shape ``(size, size, 3)``: channel 0 is 255 on walls,
channel 1 is 255 on the goal, channel 2 is 255 on the agent. Because the agent and goal are visible in every
observation, the hand-designed potentials :func:`~sb3_metashape.shaping.potentials.manhattan_potential` and
:func:`~sb3_metashape.shaping.potentials.euclidean_potential` are plain functions of an observation batch.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_metashape.common.extractors import MazeCNN
from sb3_metashape.tasks.base import Task, TaskSampler
from sb3_metashape.tasks.vec_env import ArrayVecEnv

__all__ = ["GridMazes", "GridMazeEnv", "GridMazesVecEnv"]

Cell = tuple[int, int]

#: (row, column) offset of each action: 0 up, 1 right, 2 down, 3 left
MOVES = ((-1, 0), (0, 1), (1, 0), (0, -1))
WALL, GOAL, AGENT = 0, 1, 2  # observation channels


def transition_table(walls: np.ndarray) -> np.ndarray:
    """``table[c, a]``: the flat cell (``row * size + col``) reached from flat cell ``c`` with action ``a``.

    :param walls: boolean ``(size, size)`` wall map
    """
    size = walls.shape[0]
    rows, cols = np.divmod(np.arange(size * size), size)
    table = np.empty((size * size, len(MOVES)), dtype=np.int64)
    for a, (dr, dc) in enumerate(MOVES):
        r, c = rows + dr, cols + dc
        inside = (r >= 0) & (r < size) & (c >= 0) & (c < size)
        r, c = np.where(inside, r, rows), np.where(inside, c, cols)
        blocked = walls[r, c]
        table[:, a] = np.where(blocked, rows * size + cols, r * size + c)
    return table


def goal_distances(walls: np.ndarray, goal: Cell) -> np.ndarray:
    """BFS number of steps from every cell to ``goal`` (``-1`` for walls and cells that cannot reach it).

    :param walls: boolean ``(size, size)`` wall map
    :param goal: goal cell ``(row, col)``
    """
    size = walls.shape[0]
    dist = np.full(size * size, -1, dtype=np.int64)
    start = goal[0] * size + goal[1]
    dist[start] = 0
    queue = deque([start])
    table = transition_table(walls).tolist()  # moves are reversible: BFS from the goal gives distances to it
    while queue:
        cell = queue.popleft()
        for nxt in table[cell]:
            if dist[nxt] < 0:
                dist[nxt] = dist[cell] + 1
                queue.append(nxt)
    return dist.reshape(size, size)


def start_cells(walls: np.ndarray, goal: Cell) -> np.ndarray:
    """Flat indices of the cells that can reach ``goal``, the goal excluded (where a random start may fall)."""
    distances = goal_distances(walls, goal).reshape(-1)
    return np.flatnonzero(distances > 0)


def base_image(walls: np.ndarray, goal: Cell) -> np.ndarray:
    """The observation of a map without the agent: walls in channel 0, the goal in channel 1."""
    image = np.zeros((*walls.shape, 3), dtype=np.uint8)
    image[walls, WALL] = 255
    image[goal[0], goal[1], GOAL] = 255
    return image


def _check_map(walls: np.ndarray, start: Cell, goal: Cell) -> None:
    if walls.ndim != 2 or walls.shape[0] != walls.shape[1] or walls.shape[0] < 2:
        raise ValueError(f"walls must be a square boolean map of size >= 2, got shape {walls.shape}")
    for name, (r, c) in (("start", start), ("goal", goal)):
        if not (0 <= r < walls.shape[0] and 0 <= c < walls.shape[1]) or walls[r, c]:
            raise ValueError(f"{name} {(r, c)} must be a free cell inside the map")
    if tuple(start) == tuple(goal):
        raise ValueError(f"start and goal must differ, both are {tuple(start)}")


class GridMazeEnv(gym.Env[np.ndarray, np.int64]):
    """One grid maze (see the module docstring for the rules and the observation format).

    :param walls: boolean ``(size, size)`` wall map
    :param start: start cell ``(row, col)``, where every episode begins
    :param goal: goal cell ``(row, col)``
    :param max_episode_steps: an episode is truncated after this many steps
    :param render_mode: ``None`` or ``"rgb_array"`` (the observation, 16 pixels per cell)
    :param random_start: start each episode at a uniformly drawn cell that can reach the goal (not the goal)
        instead of ``start``
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        walls: np.ndarray,
        start: Cell,
        goal: Cell,
        max_episode_steps: int = 100,
        render_mode: str | None = None,
        random_start: bool = False,
    ) -> None:
        walls = np.asarray(walls, dtype=bool)
        _check_map(walls, start, goal)
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        size = walls.shape[0]
        self.size = size
        self.walls = walls
        self.start = (int(start[0]), int(start[1]))
        self.goal = (int(goal[0]), int(goal[1]))
        self.max_episode_steps = int(max_episode_steps)
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(len(MOVES))
        self._next = transition_table(walls).tolist()
        self._start_cell = self.start[0] * size + self.start[1]
        self._goal_cell = self.goal[0] * size + self.goal[1]
        self.random_start = random_start
        self._start_cells = start_cells(walls, self.goal)
        self._obs = base_image(walls, self.goal)
        self._agent_pixels = self._obs.reshape(-1, 3)[:, AGENT]  # a view: flat cell -> agent pixel
        self._pos: int | None = None
        self._elapsed = 0

    def _place_agent(self, cell: int) -> None:
        if self._pos is not None:
            self._agent_pixels[self._pos] = 0
        self._agent_pixels[cell] = 255
        self._pos = cell

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode at the start cell (a random one with ``random_start``).

        :param seed: seeds ``self.np_random`` (drawn from only with ``random_start``)
        :param options: ``{"agent_pos": (row, col)}`` starts the episode at another free cell instead
        """
        super().reset(seed=seed)
        cell = self._start_cell
        if self.random_start:
            cell = int(self._start_cells[self.np_random.integers(len(self._start_cells))])
        options = options or {}
        if set(options) - {"agent_pos"}:
            raise ValueError(f"unknown reset options {sorted(set(options) - {'agent_pos'})}, only 'agent_pos' exists")
        if "agent_pos" in options:
            r, c = (int(v) for v in options["agent_pos"])
            if not (0 <= r < self.size and 0 <= c < self.size) or self.walls[r, c]:
                raise ValueError(f"agent_pos {(r, c)} must be a free cell inside the map")
            cell = r * self.size + c
        self._place_agent(cell)
        self._elapsed = 0
        return self._obs.copy(), {}

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._pos is None:
            raise RuntimeError("Call reset before using step method.")
        action = int(action)
        if not 0 <= action < 4:
            raise ValueError(f"action must be 0, 1, 2 or 3, got {action}")
        nxt = self._next[self._pos][action]
        if nxt != self._pos:
            self._agent_pixels[self._pos] = 0
            self._agent_pixels[nxt] = 255
            self._pos = nxt
        self._elapsed += 1
        terminated = nxt == self._goal_cell
        return self._obs.copy(), 1.0 if terminated else 0.0, terminated, self._elapsed >= self.max_episode_steps, {}

    def render(self) -> np.ndarray | None:
        """The observation scaled up to 16 pixels per cell (walls red, goal green, agent blue)."""
        if self.render_mode != "rgb_array":
            return None
        return np.repeat(np.repeat(self._obs, 16, axis=0), 16, axis=1)


class GridMazesVecEnv(ArrayVecEnv):
    """Many grid mazes of one size stepped as numpy arrays (same trajectories as :class:`GridMazeEnv`).

    :param walls: boolean wall maps, shape ``(n, size, size)``
    :param starts: start cells, shape ``(n, 2)``
    :param goals: goal cells, shape ``(n, 2)``
    :param max_episode_steps: an episode is truncated after this many steps
    :param monitor: report finished episodes in ``info["episode"]`` as SB3's ``Monitor`` does
    :param random_start: draw each episode's start cell as :class:`GridMazeEnv` does
    """

    def __init__(
        self,
        walls: np.ndarray,
        starts: np.ndarray,
        goals: np.ndarray,
        max_episode_steps: int = 100,
        monitor: bool = True,
        random_start: bool = False,
    ) -> None:
        walls = np.asarray(walls, dtype=bool)
        starts = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
        goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
        if walls.ndim != 3 or not len(walls) == len(starts) == len(goals):
            raise ValueError("need walls (n, size, size), starts (n, 2) and goals (n, 2) for the same n")
        for w, s, g in zip(walls, starts, goals):
            _check_map(w, tuple(s), tuple(g))
        n, size = len(walls), walls.shape[1]
        super().__init__(
            n, gym.spaces.Box(0, 255, (size, size, 3), np.uint8), gym.spaces.Discrete(len(MOVES)),
            max_episode_steps, monitor,
        )
        self.size = size
        self._rows = np.arange(n)
        self._next = np.stack([transition_table(w) for w in walls])
        self._start_cells = starts[:, 0] * size + starts[:, 1]
        self._goal_cells = goals[:, 0] * size + goals[:, 1]
        self.random_start = random_start
        self._random_starts = [start_cells(w, tuple(g)) for w, g in zip(walls, goals)]
        self._obs = np.stack([base_image(w, tuple(g)) for w, g in zip(walls, goals)])
        self._agent_pixels = self._obs.reshape(n, -1, 3)[:, :, AGENT]  # a view: (env, flat cell) -> agent pixel
        self._pos = self._start_cells.copy()
        self._agent_pixels[self._rows, self._pos] = 255

    def _reset_envs(self, indices: np.ndarray) -> None:
        self._agent_pixels[indices, self._pos[indices]] = 0
        self._pos[indices] = self._start_cells[indices]
        if self.random_start:
            for i in indices:
                cells = self._random_starts[i]
                self._pos[i] = cells[self.np_randoms[i].integers(len(cells))]
        self._agent_pixels[indices, self._pos[indices]] = 255

    def _advance(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        actions = actions.reshape(self.num_envs)
        if not np.all((actions >= 0) & (actions < len(MOVES))):
            raise ValueError(f"actions must be 0, 1, 2 or 3, got {actions}")
        nxt = self._next[self._rows, self._pos, actions.astype(np.int64)]
        self._agent_pixels[self._rows, self._pos] = 0
        self._agent_pixels[self._rows, nxt] = 255
        self._pos = nxt
        terminated = nxt == self._goal_cells
        return terminated.astype(np.float64), terminated

    def _observe(self) -> np.ndarray:
        return self._obs.copy()


class GridMazes(TaskSampler):
    """All ``size x size`` maps: each cell is a wall with probability ``wall_prob``, start and goal are two distinct
    uniformly drawn cells (never walls), and every map is solvable.

    Task ``k`` draws its map from ``default_rng(k)``, drawing again from the same generator until the goal can be
    reached from the start (so task ``k`` is always the same map). Different indices can give the same map (likely
    only for small sizes): :meth:`split` and :meth:`sample` count them as one task, and refuse at once a request for
    more maps than :meth:`_max_distinct_tasks` allows.

    :param size: side of the square map (>= 2; the paper uses 8)
    :param wall_prob: probability that a cell other than start and goal is a wall, in ``[0, 1]``
    :param max_episode_steps: an episode is truncated after this many steps
    :param gamma: discount factor (the paper's 0.99; also used by :meth:`optimal_values`)
    :param name: short name used in task ids
    :param random_start: start each episode at a random cell that can reach the goal rather than at the map's start
        (more of every map is seen, which helps meta-training learn V* everywhere)
    """

    #: NatureCNN needs images of at least 36x36, so the maze agents use the small :class:`MazeCNN`, sized so that a
    #: second-order meta-update stays cheap on a CPU (two 16-channel convolutions, 64 features)
    policy_kwargs: dict[str, Any] = {"features_extractor_class": MazeCNN,
                                     "features_extractor_kwargs": {"channels": (16, 16), "features_dim": 64}}

    def __init__(
        self,
        size: int = 8,
        wall_prob: float = 0.3,
        max_episode_steps: int = 100,
        gamma: float = 0.99,
        name: str = "gridmazes",
        random_start: bool = False,
    ) -> None:
        super().__init__(name, gamma)
        if int(size) != size or size < 2:
            raise ValueError(f"size must be an integer >= 2, got {size}")
        if not 0.0 <= wall_prob <= 1.0:
            raise ValueError(f"wall_prob must lie in [0, 1], got {wall_prob}")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.size = int(size)
        self.wall_prob = float(wall_prob)
        self.max_episode_steps = int(max_episode_steps)
        self.random_start = bool(random_start)

    def _params(self, index: int) -> dict[str, Any]:
        rng = np.random.default_rng(index)
        size = self.size
        while True:  # a map whose start and goal are adjacent is always solvable, so this ends quickly
            walls = rng.random((size, size)) < self.wall_prob
            start, goal = (divmod(int(c), size) for c in rng.choice(size * size, size=2, replace=False))
            walls[start] = walls[goal] = False
            if goal_distances(walls, goal)[start] > 0:
                walls.flags.writeable = False
                return {"walls": walls, "start": start, "goal": goal}

    def _param_key(self, params: dict[str, Any]) -> Any:
        return params["walls"].tobytes(), params["start"], params["goal"]

    def _max_distinct_tasks(self) -> int:
        """A bound on the distinct maps: ordered (start, goal) pairs times the wall patterns of the other cells (one
        pattern when ``wall_prob`` is 0 or 1); e.g. 48 for ``size=2`` (44 of them solvable), 9216 for ``size=3``."""
        cells = self.size * self.size
        patterns = 2 ** (cells - 2) if 0.0 < self.wall_prob < 1.0 else 1
        return cells * (cells - 1) * patterns

    def make_env(self, task: Task) -> GridMazeEnv:
        """A :class:`GridMazeEnv` of the task's map."""
        p = task.params
        return GridMazeEnv(p["walls"], p["start"], p["goal"], self.max_episode_steps, random_start=self.random_start)

    def make_vec_env(self, tasks: Sequence[Task], monitor: bool = True) -> GridMazesVecEnv:
        """A :class:`GridMazesVecEnv` of ``tasks`` (env ``i`` is ``tasks[i]``)."""
        return GridMazesVecEnv(
            np.stack([t.params["walls"] for t in tasks]),
            np.array([t.params["start"] for t in tasks]),
            np.array([t.params["goal"] for t in tasks]),
            self.max_episode_steps,
            monitor,
            self.random_start,
        )

    # --- ground truth for analysis (Fig. 2) ------------------------------------------------------------
    @staticmethod
    def optimal_values(task: Task) -> np.ndarray:
        """The true optimal state values ``V*[row, col]`` of the task's maze, shape ``(size, size)``.

        With BFS distance ``d`` to the goal, ``V* = gamma ** (d - 1)`` (the +1 comes on the step into the goal);
        ``V* = 0`` at the goal (terminal), on walls and on cells that cannot reach the goal. ``gamma`` is the
        task's distribution's; the time limit is ignored.

        :param task: a task of a :class:`GridMazes`
        """
        dist = goal_distances(task.params["walls"], task.params["goal"])
        values = np.where(dist > 0, task.distribution.gamma ** (dist - 1.0), 0.0)
        return values

    @staticmethod
    def observation_at(task: Task, cell: Cell) -> np.ndarray:
        """The observation the task's env emits with the agent at ``cell = (row, col)`` (a free cell).

        :param task: a task of a :class:`GridMazes`
        :param cell: ``(row, col)`` of the agent
        """
        walls = task.params["walls"]
        r, c = int(cell[0]), int(cell[1])
        if not (0 <= r < walls.shape[0] and 0 <= c < walls.shape[1]) or walls[r, c]:
            raise ValueError(f"cell {(r, c)} must be a free cell inside the map")
        obs = base_image(walls, task.params["goal"])
        obs[r, c, AGENT] = 255
        return obs

    @staticmethod
    def free_cell_observations(task: Task) -> tuple[np.ndarray, np.ndarray]:
        """Every free cell (goal included, row-major order) and the observation with the agent there.

        :param task: a task of a :class:`GridMazes`
        :return: ``cells`` of shape ``(k, 2)`` (``[row, col]``) and ``observations`` of shape ``(k, size, size, 3)``
        """
        walls = task.params["walls"]
        cells = np.argwhere(~walls)
        obs = np.repeat(base_image(walls, task.params["goal"])[None], len(cells), axis=0)
        obs[np.arange(len(cells)), cells[:, 0], cells[:, 1], AGENT] = 255
        return cells, obs
