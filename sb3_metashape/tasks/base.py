"""The task-distribution interface shared by every domain.

A :class:`TaskSampler` is a seeded distribution over tasks (MDPs that share one observation space).
A split of it (:class:`TaskSet`) is a ``TaskSampler`` too, over a fixed list of tasks, so that meta-training
(``MetaDQN("MlpPolicy", train)``) and meta-testing (``for task in test: ...``) read the same way.

Every task is addressed by an integer *index*: ``dist.task(k)`` always builds the same task, so a task id
(``"<distribution name>/<k>"``) is stable across processes and runs.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

__all__ = ["Task", "TaskSampler", "TaskSet", "as_rng"]

#: :meth:`TaskSampler.split` and :meth:`TaskSampler.sample` give up after this many consecutive draws that find no
#: new task (where the distribution's size is neither known nor bounded). After that many misses in a row, a new
#: task turns up in fewer than 3 draws in 1000 (95% confidence): a request that is still possible would take
#: thousands of draws per task, and an impossible one is refused within a second.
EXHAUSTED_AFTER = 1000


def as_rng(seed: int | np.random.Generator | None) -> np.random.Generator:
    """Return ``seed`` if it is already a generator, else a new generator seeded with it."""
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


@dataclass(frozen=True)
class Task:
    """One task (MDP) of a distribution.

    :param distribution: the :class:`TaskSampler` that built it (knows how to make its env)
    :param index: the task's index in that distribution; ``distribution.task(index)`` rebuilds it
    :param params: the task's parameters (pole length, maze map, level seed, ...)
    """

    distribution: TaskSampler = field(repr=False, compare=False)
    index: int
    params: dict[str, Any] = field(compare=False)

    @property
    def task_id(self) -> str:
        """Stable id ``"<distribution name>/<index>"``."""
        return f"{self.distribution.name}/{self.index}"

    def make_env(self) -> gym.Env:
        """A fresh gymnasium env of this task."""
        return self.distribution.make_env(self)

    def __hash__(self) -> int:
        return hash(self.task_id)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Task) and other.task_id == self.task_id


class TaskSampler(abc.ABC):
    """A seeded distribution over tasks.

    Subclasses implement :meth:`_params` (the parameters of task ``k``) and :meth:`make_env`; they may override
    :meth:`make_vec_env` with a faster vectorised form, :meth:`_num_tasks` where the distribution is finite and
    :meth:`_max_distinct_tasks` where different indices can give the same task but their number can be bounded.

    :param name: short name used in task ids
    :param gamma: discount factor of the domain
    """

    #: keyword arguments for the MD3QN / SB3 policy that suit this domain (e.g. a features extractor)
    policy_kwargs: dict[str, Any] = {}

    def __init__(self, name: str, gamma: float = 0.99) -> None:
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {gamma}")
        self.name = name
        self.gamma = float(gamma)

    # --- what a domain defines -------------------------------------------------------------------------
    @abc.abstractmethod
    def _params(self, index: int) -> dict[str, Any]:
        """The parameters of task ``index`` (deterministic in ``index``)."""

    @abc.abstractmethod
    def make_env(self, task: Task) -> gym.Env:
        """A fresh gymnasium env for ``task``."""

    def _num_tasks(self) -> int | None:
        """How many distinct task indices exist (``None``: effectively unbounded)."""
        return None

    def _max_distinct_tasks(self) -> int | None:
        """At most how many distinct tasks (distinct :meth:`_param_key`) the distribution holds (``None``: unknown).

        :meth:`split` and :meth:`sample` refuse a request for more at once. The default is :meth:`_num_tasks`; a
        sampler whose indices can repeat a task overrides it with a bound where one is known (GridMazes).
        """
        return self._num_tasks()

    def _index_space(self) -> int:
        """Task indices are drawn from ``range(_index_space())``."""
        n = self._num_tasks()
        return n if n is not None else 2**31 - 1

    def _param_key(self, params: dict[str, Any]) -> Any:
        """A hashable key such that two indices with the same key are the same task (used to keep splits disjoint)."""
        return None

    # --- the shared surface ----------------------------------------------------------------------------
    @property
    def observation_space(self) -> gym.spaces.Space:
        return self._probe_env().observation_space

    @property
    def action_space(self) -> gym.spaces.Space:
        return self._probe_env().action_space

    def _probe_env(self) -> gym.Env:
        if getattr(self, "_probe", None) is None:
            self._probe = self.make_env(self.task(0))
        return self._probe

    def task(self, index: int) -> Task:
        """The task with index ``index`` (always the same task for the same index)."""
        index = int(index)
        if index < 0 or index >= self._index_space():
            raise ValueError(f"task index {index} outside [0, {self._index_space()})")
        return Task(self, index, self._params(index))

    def sample(self, n: int, seed: int | np.random.Generator | None = None) -> list[Task]:
        """``n`` distinct tasks drawn with ``seed`` (a meta-batch)."""
        return [self.task(int(k)) for k in self._draw_indices(n, as_rng(seed))]

    def _draw_indices(self, n: int, rng: np.random.Generator) -> list[int]:
        space = self._index_space()
        bound = self._max_distinct_tasks()
        limit = space if bound is None else min(space, bound)
        if n > limit:
            raise ValueError(f"{self.name} holds at most {limit} distinct tasks, cannot draw {n}")
        chosen: list[int] = []
        seen_key: set[Any] = set()
        if space <= 10 * n:  # a small family: walk one permutation of all its indices
            for k in rng.permutation(space):
                if len(chosen) == n:
                    break
                if self._claim_new_task(int(k), seen_key):
                    chosen.append(int(k))
            if len(chosen) < n:
                raise ValueError(f"{self.name}: its {space} task indices hold only {len(chosen)} distinct tasks, "
                                 f"cannot draw {n}")
            return chosen
        seen_idx: set[int] = set()
        misses = 0  # consecutive draws that found no new task
        while len(chosen) < n:
            if misses == EXHAUSTED_AFTER:
                raise ValueError(
                    f"{self.name}: found only {len(chosen)} distinct tasks, cannot draw {n} (the last "
                    f"{EXHAUSTED_AFTER} draws found no new one: the distribution seems to hold fewer distinct tasks)"
                )
            k = int(rng.integers(space))
            misses += 1
            if k in seen_idx:
                continue
            seen_idx.add(k)
            if self._claim_new_task(k, seen_key):
                chosen.append(k)
                misses = 0
        return chosen

    def _claim_new_task(self, index: int, seen_keys: set[Any]) -> bool:
        """Whether task ``index`` differs from the tasks already drawn; if it does, its key joins ``seen_keys``.

        :param index: the candidate task index
        :param seen_keys: the :meth:`_param_key` of the tasks drawn so far (updated in place)
        """
        key = self._param_key(self._params(index))
        if key is None:
            return True
        if key in seen_keys:
            return False
        seen_keys.add(key)
        return True

    def split(self, n_train: int, n_test: int, seed: int) -> tuple[TaskSet, TaskSet]:
        """Disjoint meta-train and meta-test sets, deterministic for ``seed``.

        :param n_train: number of meta-training tasks
        :param n_test: number of meta-testing tasks
        :param seed: the run's seed (the paper fixes the split at the start of each run)
        """
        if n_train < 1 or n_test < 0:
            raise ValueError(f"need n_train >= 1 and n_test >= 0, got {n_train}, {n_test}")
        indices = self._draw_indices(n_train + n_test, as_rng(seed))
        tasks = [self.task(k) for k in indices]
        return (TaskSet(self, tasks[:n_train], name=f"{self.name}-train{seed}"),
                TaskSet(self, tasks[n_train:], name=f"{self.name}-test{seed}"))

    def make_vec_env(self, tasks: Sequence[Task], monitor: bool = True) -> VecEnv:
        """One VecEnv that steps ``tasks`` side by side (env ``i`` is ``tasks[i]``).

        The default is a :class:`DummyVecEnv` of :meth:`make_env`; domains that can step all their tasks as one
        numpy array override it.
        """
        fns: list[Callable[[], gym.Env]] = [
            (lambda t=t: Monitor(t.make_env()) if monitor else t.make_env()) for t in tasks
        ]
        return DummyVecEnv(fns)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_probe", None)  # a live env does not pickle (samplers are saved inside models)
        return state

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


class TaskSet(TaskSampler):
    """A fixed, finite set of tasks of a distribution (a split); iterable, indexable, with ``len()``.

    :param base: the distribution the tasks come from
    :param tasks: the tasks
    :param name: a name for the set
    """

    def __init__(self, base: TaskSampler, tasks: Sequence[Task], name: str | None = None) -> None:
        super().__init__(base.name, base.gamma)
        self.base = base
        self.tasks = list(tasks)
        self.set_name = name or base.name
        self.policy_kwargs = base.policy_kwargs

    def _params(self, index: int) -> dict[str, Any]:
        return self.base._params(index)

    def make_env(self, task: Task) -> gym.Env:
        return self.base.make_env(task)

    def make_vec_env(self, tasks: Sequence[Task], monitor: bool = True) -> VecEnv:
        return self.base.make_vec_env(tasks, monitor=monitor)

    @property
    def observation_space(self) -> gym.spaces.Space:
        return self.base.observation_space

    @property
    def action_space(self) -> gym.spaces.Space:
        return self.base.action_space

    def task(self, index: int) -> Task:
        return self.base.task(index)

    def sample(self, n: int, seed: int | np.random.Generator | None = None) -> list[Task]:
        """``n`` distinct tasks of this set drawn with ``seed``."""
        if n > len(self.tasks):
            raise ValueError(f"{self.set_name} holds {len(self.tasks)} tasks, cannot draw {n}")
        picks = as_rng(seed).choice(len(self.tasks), size=n, replace=False)
        return [self.tasks[int(i)] for i in picks]

    def split(self, n_train: int, n_test: int, seed: int) -> tuple[TaskSet, TaskSet]:
        if n_train + n_test > len(self.tasks):
            raise ValueError(f"{self.set_name} holds {len(self.tasks)} tasks, cannot split {n_train} + {n_test}")
        order = as_rng(seed).permutation(len(self.tasks))
        tasks = [self.tasks[int(i)] for i in order]
        return (TaskSet(self.base, tasks[:n_train], f"{self.set_name}-train{seed}"),
                TaskSet(self.base, tasks[n_train:n_train + n_test], f"{self.set_name}-test{seed}"))

    def __len__(self) -> int:
        return len(self.tasks)

    def __iter__(self) -> Iterator[Task]:
        return iter(self.tasks)

    def __getitem__(self, i: int) -> Task:
        return self.tasks[i]

    def __repr__(self) -> str:
        return f"TaskSet({self.set_name!r}, {len(self.tasks)} tasks)"
