"""A user's own task distribution (TaskDistribution) and MiniGrid layouts: splits, refusals, meta-training, shaping."""

import copy
import pickle
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control import CartPoleEnv

from sb3_metashape import MetaDQN, PotentialShapingWrapper, Prior
from sb3_metashape.tasks import TaskDistribution
from sb3_metashape.tasks.distribution import params_key

SMOKE = {"meta_batch_size": 3, "steps_per_task": 20, "gradient_steps": 2, "batch_size": 16, "buffer_size": 500,
         "seed": 0}


def gravity(index: int) -> dict:
    return {"gravity": float(np.random.default_rng(index).uniform(5.0, 15.0))}


def gravity_cartpole(params: dict) -> gym.Env:
    env = CartPoleEnv()
    env.gravity = params["gravity"]
    return gym.wrappers.TimeLimit(env, 100)


def test_splits_are_disjoint_seeded_and_stable_across_instances():
    train, test = TaskDistribution("gravity", gravity, gravity_cartpole).split(20, 5, seed=0)
    again = TaskDistribution("gravity", gravity, gravity_cartpole).split(20, 5, seed=0)
    ids = [t.task_id for t in [*train, *test]]
    assert ids == [t.task_id for t in [*again[0], *again[1]]] and len(set(ids)) == 25
    assert ids != [t.task_id for part in TaskDistribution("gravity", gravity, gravity_cartpole).split(20, 5, seed=1)
                   for t in part]
    assert all(t.task_id.startswith("gravity/") for t in train)
    assert test[0].params == gravity(test[0].index)  # task k is params(k)
    assert test[0].make_env().unwrapped.gravity == test[0].params["gravity"]


def test_a_finite_family_is_one_call_and_its_splits_use_each_task_once():
    family = [{"gravity": g} for g in (5.0, 7.5, 9.8, 12.0, 15.0)]
    dist = TaskDistribution("planets", family, gravity_cartpole)
    train, test = dist.split(3, 2, seed=0)
    assert sorted(t.params["gravity"] for t in [*train, *test]) == [5.0, 7.5, 9.8, 12.0, 15.0]
    assert [t.index for part in (train, test) for t in part] == [2, 4, 3, 0, 1]  # pinned: a change moves the split
    start = time.perf_counter()
    with pytest.raises(ValueError, match="at most 5 distinct tasks, cannot draw 6"):
        dist.split(4, 2, seed=0)
    assert time.perf_counter() - start < 0.1


def test_repeated_tasks_count_once_and_impossible_requests_are_refused_fast():
    with pytest.raises(ValueError, match="parameter sets 0 and 2 make the same task"):
        TaskDistribution("dup", [{"g": 1.0}, {"g": 2.0}, {"g": 1.0}], gravity_cartpole)
    # 40 indices, then unbounded ones, that hold 4 distinct tasks: a split holds each once, and 5 cannot be drawn
    few = TaskDistribution("few", lambda k: {"gravity": 5.0 + k % 4}, gravity_cartpole, num_tasks=40)
    unbounded = TaskDistribution("few", lambda k: {"gravity": 5.0 + k % 4}, gravity_cartpole)
    for dist in (few, unbounded):
        assert sorted(t.params["gravity"] for part in dist.split(2, 2, seed=0) for t in part) == [5.0, 6.0, 7.0, 8.0]
    start = time.perf_counter()
    with pytest.raises(ValueError, match="few: its 40 task indices hold only 4 distinct tasks, cannot draw 5$"):
        few.split(3, 2, seed=0)  # after one pass over the indices
    with pytest.raises(ValueError, match="few: found only 4 distinct tasks, cannot draw 5 .the last 1000 draws"):
        unbounded.split(3, 2, seed=0)
    assert time.perf_counter() - start < 2.0


def test_bad_parameters_are_refused_with_what_is_wrong():
    with pytest.raises(TypeError, match=r"params\['env'\] is a CartPoleEnv.*pass a task_key"):
        TaskDistribution("objects", lambda k: {"env": CartPoleEnv()}, gravity_cartpole)
    with pytest.raises(ValueError, match="params must be deterministic"):
        TaskDistribution("random", lambda k: {"g": float(np.random.uniform())}, gravity_cartpole)
    with pytest.raises(TypeError, match="parameters of task 0 are of type list, not a dict"):
        TaskDistribution("lists", lambda k: [k], gravity_cartpole)
    with pytest.raises(TypeError, match="params must be a function of the task index or a sequence of dicts"):
        TaskDistribution("str", "CartPole-v1", gravity_cartpole)
    with pytest.raises(ValueError, match="num_tasks=3 but 2 parameter sets"):
        TaskDistribution("n", [{"g": 1.0}, {"g": 2.0}], gravity_cartpole, num_tasks=3)
    with pytest.raises(TypeError, match="num_tasks must be an integer or None, got 5.0"):
        TaskDistribution("n", gravity, gravity_cartpole, num_tasks=5.0)
    with pytest.raises(TypeError, match=r"params\['w'\] is a numpy array of objects"):
        params_key({"w": np.array([CartPoleEnv()], dtype=object)})
    with pytest.raises(TypeError, match=r"params has the key 3, which is not a string"):
        params_key({3: "x"})
    # numpy values and nested containers are keyed by value; a task_key names tasks by anything hashable
    assert params_key({"w": np.eye(2), "n": np.int64(3), "xs": [1, (2, 3)]}) == \
        params_key({"n": 3, "xs": [1, [2, 3]], "w": np.eye(2)})
    assert len({params_key(v) for v in (True, 1, 1.0)}) == 3 and params_key(np.nan) == params_key(float("nan"))
    TaskDistribution("nan", lambda k: {"g": float("nan"), "k": k}, gravity_cartpole)  # NaN is the same each time
    objects = TaskDistribution("objects", lambda k: {"env": CartPoleEnv(), "id": k % 3}, lambda p: p["env"],
                               task_key=lambda p: p["id"], num_tasks=30)
    assert sorted(t.params["id"] for t in objects.sample(3, seed=0)) == [0, 1, 2]


def test_tasks_whose_spaces_differ_are_refused_naming_both():
    def make(params: dict) -> gym.Env:
        return gym.make("CartPole-v1") if params["k"] < 3 else gym.make("MountainCar-v0")

    dist = TaskDistribution("mixed", lambda k: {"k": k}, make, num_tasks=6)
    with pytest.raises(ValueError, match=r"task 0 has observation_space Box.*\(4,\).*and task [3-5] has Box.*\(2,\)"):
        dist.split(4, 2, seed=0)
    ok = TaskDistribution("mixed", lambda k: {"k": k}, make, num_tasks=3)
    assert len(ok.split(2, 1, seed=0)[0]) == 2


def assert_shapes_by_the_saved_prior(model: MetaDQN, task, path: Path) -> None:
    """The prior saved from ``model`` loads, and shapes ``task``'s env by ``r + gamma Phi(s') - Phi(s)``."""
    model.save_prior(path)
    prior = Prior.load(path)
    env = PotentialShapingWrapper(task.make_env(), prior)
    obs, _ = env.reset(seed=0)
    for action in (0, 1, 1, 0):
        next_obs, reward, terminated, truncated, info = env.step(action)
        phi_next = 0.0 if terminated else prior.value(next_obs)
        assert reward == pytest.approx(info["original_reward"] + prior.gamma * phi_next - prior.value(obs), abs=1e-5)
        if terminated or truncated:
            break
        obs = next_obs


def test_meta_training_saves_a_prior_that_shapes_a_held_out_task(tmp_path):
    train, test = TaskDistribution("gravity", gravity, gravity_cartpole).split(6, 2, seed=0)
    model = MetaDQN("MlpPolicy", train, **SMOKE).learn(120)
    assert pickle.loads(pickle.dumps(train))[0] == train[0]  # samplers travel with models and to worker processes
    assert_shapes_by_the_saved_prior(model, test[0], tmp_path / "prior.pt")


def minigrid_layouts(*args, **kwargs):
    pytest.importorskip("minigrid")
    from sb3_metashape.tasks import minigrid_layouts as layouts

    return layouts(*args, **kwargs)


def test_minigrid_layouts_are_distinct_held_out_maps_with_the_whole_grid_as_observation():
    layouts = minigrid_layouts("MiniGrid-SimpleCrossingS9N1-v0")
    train, test = layouts.split(30, 8, seed=0)
    keys = {layouts._param_key(t.params) for t in [*train, *test]}
    assert len(keys) == 38  # seeds that give the same grid count once
    env = test[0].make_env()
    first, _ = env.reset()
    for action in (0, 1, 0, 1):
        env.step(action)
    again, _ = env.reset()
    assert first.shape == (9, 9, 3) and np.array_equal(first, again)  # every episode is the task's layout
    assert env.action_space == gym.spaces.Discrete(4)  # the four absolute moves
    assert minigrid_layouts(move_actions=False).action_space == gym.spaces.Discrete(7)  # MiniGrid's own actions
    with pytest.raises(ValueError, match="only 42 distinct tasks"):
        layouts.split(40, 8, seed=0)
    with pytest.raises(ValueError, match="not a registered MiniGrid env"):
        minigrid_layouts("CartPole-v1")
    again = pickle.loads(pickle.dumps(train))  # to worker processes, by plain pickle
    assert again[0] == train[0] and layouts._param_key(again[0].params) == layouts._param_key(train[0].params)


def test_minigrid_meta_trains_and_shapes_a_held_out_layout(tmp_path):
    layouts = minigrid_layouts()
    train, test = layouts.split(6, 2, seed=0)
    model = MetaDQN("CnnPolicy", train, policy_kwargs=layouts.policy_kwargs, **SMOKE).learn(120)
    assert_shapes_by_the_saved_prior(model, test[0], tmp_path / "prior.pt")


def test_the_minigrid_oracle_is_gamma_to_the_goal_distance_that_the_env_itself_gives():
    """Phi at every reachable cell against an independent computation: the shortest number of moves to the goal,
    found by stepping copies of the env itself (a search over the agent's cells)."""
    from sb3_metashape.tasks.minigrid import LayoutOraclePotential

    layouts = minigrid_layouts()
    for task in layouts.split(3, 2, seed=1)[1]:
        env = task.make_env()
        start, _ = env.reset()
        observation = {tuple(env.unwrapped.agent_pos): start}
        successors: dict[tuple, set] = {}
        frontier = [env]
        while frontier:  # every cell the agent can reach, and which cells one move leads to
            nxt = []
            for here in frontier:
                cell = tuple(here.unwrapped.agent_pos)
                successors[cell] = set()
                for action in range(4):
                    there = copy.deepcopy(here)
                    obs, reward, terminated, _, _ = there.step(action)
                    if terminated:
                        assert reward > 0  # no lava in the crossings
                        successors[cell].add("goal")
                        continue
                    to = tuple(there.unwrapped.agent_pos)
                    successors[cell].add(to)
                    if to not in observation:
                        observation[to] = obs
                        nxt.append(there)
            frontier = nxt
        distance = {"goal": 0}
        for _ in successors:  # moves to the goal: round r names the cells one move from those of round r - 1
            before = dict(distance)
            for cell, tos in successors.items():
                known = [before[t] for t in tos if t in before]
                if known and cell not in distance:
                    distance[cell] = min(known) + 1
        oracle = LayoutOraclePotential(task)
        assert len(successors) > 30 and set(distance) == {"goal", *successors}
        for cell, obs in observation.items():
            assert oracle(obs[None])[0] == pytest.approx(layouts.gamma ** (distance[cell] - 1)), cell
    with pytest.raises(ValueError, match="needs move_actions=True"):
        LayoutOraclePotential(minigrid_layouts(move_actions=False).task(0))
    with pytest.raises(ValueError, match=r"also holds \['door', 'key'\]"):
        LayoutOraclePotential(minigrid_layouts("MiniGrid-DoorKey-5x5-v0").task(0))


def test_the_minigrid_oracle_is_the_discounted_return_of_its_greedy_path_under_the_goal_reward():
    """Under ``goal_reward`` (1 at the goal) the return of the shortest path is ``gamma ** (d - 1)``, the oracle's
    value at the start; MiniGrid's own reward on that path is smaller and depends on ``max_steps``."""
    from sb3_metashape.tasks.minigrid import LayoutOraclePotential

    def greedy_path_rewards(task):
        oracle, env = LayoutOraclePotential(task), task.make_env()
        start, _ = env.reset()
        rewards = []
        for _ in range(100):
            def value(action, here=env):
                there = copy.deepcopy(here)
                obs, _, terminated, _, _ = there.step(action)
                return 2.0 if terminated else oracle(obs[None])[0]
            _, reward, terminated, truncated, _ = env.step(max(range(4), key=value))
            rewards.append(reward)
            if terminated or truncated:
                return oracle(start[None])[0], rewards, terminated

    layouts = minigrid_layouts("MiniGrid-SimpleCrossingS9N2-v0", max_steps=40)
    task = layouts.split(3, 2, seed=0)[1][0]
    phi_start, rewards, terminated = greedy_path_rewards(task)
    assert terminated and rewards[-1] == 1.0 and not any(rewards[:-1])
    assert sum(layouts.gamma ** t * r for t, r in enumerate(rewards)) == pytest.approx(phi_start)
    own = minigrid_layouts("MiniGrid-SimpleCrossingS9N2-v0", goal_reward=False, max_steps=40).task(task.index)
    _, own_rewards, _ = greedy_path_rewards(own)
    assert own_rewards[-1] == pytest.approx(1 - 0.9 * len(rewards) / 40)  # MiniGrid's reward: the time taken counts
    env = task.make_env()
    env.reset()
    steps = [env.step(3) for _ in range(40)]  # up, into the top wall: truncated at max_steps
    assert [s[3] for s in steps] == [False] * 39 + [True] and not any(s[2] for s in steps)
    with pytest.raises(ValueError, match="max_steps must be a positive int"):
        minigrid_layouts(max_steps=0)
