"""The task-sampler interface: seeded splits and samples, and how an impossible request is refused."""

import time
from typing import Any

import gymnasium as gym
import pytest

from sb3_metashape.tasks import CartPoles, GridMazes, TaskSampler
from sb3_metashape.tasks.base import EXHAUSTED_AFTER


class FewTasks(TaskSampler):
    """Seven distinct tasks behind 2**31 - 1 indices, and no bound the sampler knows of."""

    def __init__(self) -> None:
        super().__init__("few")
        self.params_calls = 0

    def _params(self, index: int) -> dict[str, Any]:
        self.params_calls += 1
        return {"x": index % 7}

    def _param_key(self, params: dict[str, Any]) -> Any:
        return params["x"]

    def make_env(self, task: Any) -> gym.Env:
        raise NotImplementedError


def test_a_run_of_draws_finding_nothing_new_stops_the_search():
    few = FewTasks()
    train, test = few.split(4, 3, seed=0)
    assert sorted(t.params["x"] for t in [*train, *test]) == list(range(7))
    few = FewTasks()
    start = time.perf_counter()
    with pytest.raises(ValueError, match=f"found only 7 distinct tasks, cannot draw 8 .the last {EXHAUSTED_AFTER} "):
        few.split(5, 3, seed=0)
    assert time.perf_counter() - start < 1.0
    assert few.params_calls <= 7 + EXHAUSTED_AFTER + 50  # the draws to find the seven, then one run of misses
    with pytest.raises(ValueError, match="found only 7 distinct tasks"):
        FewTasks().sample(100_000, seed=0)


def test_a_known_bound_refuses_at_once():
    single = CartPoles(pole_length_range=(1.0, 1.0))
    start = time.perf_counter()
    with pytest.raises(ValueError, match="at most 1 distinct tasks, cannot draw 6"):
        single.split(5, 1, seed=0)
    assert time.perf_counter() - start < 1.0
    assert len(single.sample(1, seed=0)) == 1


def test_seeded_splits_are_the_same_tasks():
    """Sweeps rely on fixed splits: the indices a seed draws are pinned (a change here changes every sweep)."""
    pinned = [1826701614, 1367864806, 1097657231, 579362555, 661058651, 87989972, 161576974, 35492826]
    assert [t.index for part in CartPoles().split(6, 2, seed=0) for t in part] == pinned
    tiny = [t.index for part in GridMazes(size=2).split(30, 10, seed=0) for t in part]  # repeated maps skipped
    assert tiny[:8] == pinned and tiny[-3:] == [1710093347, 495300371, 2023172498] and len(tiny) == 40
    first = [t.index for part in CartPoles().split(20, 5, seed=3) for t in part]
    assert first == [t.index for part in CartPoles().split(20, 5, seed=3) for t in part]
    assert first != [t.index for part in CartPoles().split(20, 5, seed=4) for t in part]
