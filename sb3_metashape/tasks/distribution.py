"""``TaskDistribution``: a task distribution from two functions, for task families the package does not ship.

A user's family of envs (a gymnasium env with a physics parameter, a list of level files, a procedurally generated
map) becomes a :class:`~sb3_metashape.tasks.TaskSampler` without subclassing: ``params(index)`` gives task
``index``'s parameters and ``make_env(params)`` builds its env. Splits, meta-batches, VecEnvs, task ids and every
tool that takes a sampler (``MetaDQN``, the meta-test agents, ``PotentialShapingWrapper``) then work on it.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_metashape.tasks.base import Task, TaskSampler

__all__ = ["TaskDistribution", "params_key"]

#: the scalar parameter values :func:`params_key` takes as they are (numpy scalars are taken by their value)
JSON_SCALARS = (str, int, float, bool, type(None))


def params_key(params: Any, where: str = "params") -> Hashable:
    """A hashable key equal for equal parameters: nested dicts, lists and tuples of JSON values, numpy arrays and
    numpy scalars. Values of different types differ (``True``, ``1`` and ``1.0`` are three tasks); NaN equals NaN.

    :param params: a task's parameters
    :param where: the name of ``params`` in error messages
    :raises TypeError: a value of another type, or a numpy array of objects (naming where it is)
    """
    if isinstance(params, np.generic):
        params = params.item()
    if isinstance(params, JSON_SCALARS):
        if isinstance(params, float) and params != params:
            return "float", "nan"
        return type(params).__name__, params
    if isinstance(params, np.ndarray):
        if params.dtype == object:
            raise TypeError(f"{where} is a numpy array of objects; use a numeric array or a list")
        return "ndarray", str(params.dtype), params.shape, params.tobytes()
    if isinstance(params, Mapping):
        for key in params:
            if not isinstance(key, str):
                raise TypeError(f"{where} has the key {key!r}, which is not a string")
        return tuple(sorted((key, params_key(value, f"{where}[{key!r}]")) for key, value in params.items()))
    if isinstance(params, (list, tuple)):
        return tuple(params_key(value, f"{where}[{i}]") for i, value in enumerate(params))
    raise TypeError(
        f"{where} is a {type(params).__name__}; task parameters may hold strings, numbers, booleans, None, lists, "
        "dicts and numpy arrays (pass a task_key to name tasks by something else)"
    )


class TaskDistribution(TaskSampler):
    """A task distribution given by a parameter function and an env factory.

    Task ``k`` is ``make_env(params(k))`` and has the id ``"<name>/<k>"``, so a task is the same task in every
    process and run as long as ``params`` is deterministic in ``k`` (seed a generator with ``k``; a ``params`` that
    gives two different results for task 0 is refused). Tasks with equal parameters (or equal ``task_key``) are the
    same task: splits and meta-batches hold each at most once, and a request for more distinct tasks than there are
    is refused. Every task must have the spaces of task 0; :meth:`split` and :meth:`sample` build each task they
    draw once to check it, and refuse a mismatch naming both tasks.

    .. code-block:: python

        import gymnasium as gym
        import numpy as np
        from sb3_metashape.tasks import TaskDistribution

        def gravity(index):  # task index -> its parameters, the same every time
            return {"gravity": float(np.random.default_rng(index).uniform(5.0, 15.0))}

        def make_env(params):
            env = gym.make("CartPole-v1")
            env.unwrapped.gravity = params["gravity"]
            return env

        tasks = TaskDistribution("gravity-cartpoles", gravity, make_env)
        train, test = tasks.split(100, 10, seed=0)

        levels = TaskDistribution("levels", [{"file": "a.txt"}, {"file": "b.txt"}], make_level_env)  # finite family

    :param name: short name used in task ids
    :param params: ``params(index) -> dict`` (deterministic in ``index``), or a sequence of dicts: a finite family
        whose task ``k`` is ``params[k]``
    :param make_env: ``make_env(params) -> gym.Env``, a fresh env of the task with these parameters
    :param gamma: the discount factor of the tasks
    :param num_tasks: how many task indices exist (``None``: unbounded, indices ``0 .. 2**31 - 2``); a sequence of
        params gives its length
    :param task_key: ``task_key(params) -> hashable``, equal for two parameter sets that make the same task (the
        default compares the parameters themselves, see :func:`params_key`)
    :param policy_kwargs: SB3 policy keyword arguments that suit the tasks (e.g. a features extractor)
    """

    def __init__(
        self,
        name: str,
        params: Callable[[int], dict[str, Any]] | Sequence[dict[str, Any]],
        make_env: Callable[[dict[str, Any]], gym.Env],
        gamma: float = 0.99,
        num_tasks: int | None = None,
        task_key: Callable[[dict[str, Any]], Hashable] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(name, gamma)
        if not callable(make_env):
            raise TypeError(f"make_env must be callable, got {type(make_env).__name__}")
        if task_key is not None and not callable(task_key):
            raise TypeError(f"task_key must be callable, got {type(task_key).__name__}")
        self._make = make_env
        self._task_key = task_key
        self.policy_kwargs = dict(policy_kwargs or {})
        if callable(params):
            self._param_fn: Callable[[int], dict[str, Any]] | None = params
            self._param_list: list[dict[str, Any]] | None = None
            if num_tasks is not None and (isinstance(num_tasks, bool) or not isinstance(num_tasks, (int, np.integer))):
                raise TypeError(f"num_tasks must be an integer or None, got {num_tasks!r}")
            if num_tasks is not None and num_tasks < 1:
                raise ValueError(f"num_tasks must be >= 1 or None, got {num_tasks}")
            self._num_indices = None if num_tasks is None else int(num_tasks)
        elif isinstance(params, Sequence) and not isinstance(params, (str, bytes)):
            if num_tasks is not None and num_tasks != len(params):
                raise ValueError(f"num_tasks={num_tasks} but {len(params)} parameter sets were given")
            if not params:
                raise ValueError("need at least one task's parameters")
            self._param_fn, self._param_list, self._num_indices = None, list(params), len(params)
        else:
            raise TypeError(f"params must be a function of the task index or a sequence of dicts, got "
                            f"{type(params).__name__}")
        if self._param_list is not None:
            self._refuse_repeats()
        else:
            first, again = self._param_key(self._params(0)), self._param_key(self._params(0))
            if first != again:
                raise ValueError(f"{name}: params(0) gave two different results; params must be deterministic in "
                                 "the task index (seed a generator with it)")
        self._checked: set[int] = set()

    # --- what TaskSampler asks of a distribution -----------------------------------------------------------
    def _params(self, index: int) -> dict[str, Any]:
        params = self._param_list[index] if self._param_list is not None else self._param_fn(index)  # type: ignore[misc]
        if not isinstance(params, Mapping):
            raise TypeError(f"{self.name}: the parameters of task {index} are of type {type(params).__name__}, "
                            "not a dict")
        return dict(params)

    def make_env(self, task: Task) -> gym.Env:
        return self._make(task.params)

    def _num_tasks(self) -> int | None:
        return self._num_indices

    def _param_key(self, params: dict[str, Any]) -> Hashable:
        if self._task_key is None:
            return params_key(params)
        key = self._task_key(params)
        try:
            hash(key)
        except TypeError:
            raise TypeError(f"{self.name}: task_key returned an unhashable {type(key).__name__}") from None
        return key

    def _draw_indices(self, n: int, rng: np.random.Generator) -> list[int]:
        indices = super()._draw_indices(n, rng)
        for index in indices:
            self._check_spaces(index)
        return indices

    # --- checks ----------------------------------------------------------------------------------------------
    def _refuse_repeats(self) -> None:
        """A finite family lists each task once."""
        first_of: dict[Hashable, int] = {}
        for index in range(self._num_indices):  # type: ignore[arg-type]
            key = self._param_key(self._params(index))
            if key in first_of:
                raise ValueError(f"{self.name}: parameter sets {first_of[key]} and {index} make the same task; "
                                 "list each task once")
            first_of[key] = index

    def _check_spaces(self, index: int) -> None:
        """Task ``index`` has the observation and action spaces of task 0."""
        if index in self._checked:
            return
        reference = self._probe_env()
        if index != 0:
            env = self.task(index).make_env()
            try:
                for kind in ("observation_space", "action_space"):
                    ours, theirs = getattr(reference, kind), getattr(env, kind)
                    if ours != theirs:
                        raise ValueError(f"{self.name}: tasks must share their spaces, but task 0 has {kind} {ours} "
                                         f"and task {index} has {theirs}")
            finally:
                env.close()
        self._checked.add(index)
