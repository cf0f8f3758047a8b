"""GridMazes: maps, rules, observations, V*, the array VecEnv, potentials and MazeCNN with stock DQN."""

import time
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_metashape.common.extractors import MazeCNN
from sb3_metashape.tasks import GridMazes, Task, TaskSampler, euclidean_potential, manhattan_potential
from sb3_metashape.tasks.mazes import GridMazeEnv, GridMazesVecEnv

# 5x5 map for hand-checked cases (S start, G goal, # wall):
#   S . # . .
#   . . # . .
#   # . # # .
#   . . . # G
#   # # . . .
WALLS = np.array(
    [
        [0, 0, 1, 0, 0],
        [0, 0, 1, 0, 0],
        [1, 0, 1, 1, 0],
        [0, 0, 0, 1, 0],
        [1, 1, 0, 0, 0],
    ],
    dtype=bool,
)
START, GOAL = (0, 0), (3, 4)
UP, RIGHT, DOWN, LEFT = range(4)


def agent_cell(obs):
    cells = np.argwhere(obs[:, :, 2] == 255)
    assert len(cells) == 1
    return tuple(int(v) for v in cells[0])


def test_maps_solvable_valid_and_deterministic():
    dist = GridMazes()
    for k in range(300):
        task = dist.task(k)
        walls, start, goal = task.params["walls"], task.params["start"], task.params["goal"]
        assert walls.shape == (8, 8) and walls.dtype == bool
        assert start != goal and not walls[start] and not walls[goal]
        assert GridMazes.optimal_values(task)[start] > 0  # the goal can be reached from the start
    walls = np.array([dist.task(k).params["walls"] for k in range(300)])
    assert 0.2 < walls.mean() < 0.35  # wall_prob 0.3, a little less after freeing start/goal and resampling
    again = GridMazes().task(17).params
    np.testing.assert_array_equal(again["walls"], dist.task(17).params["walls"])
    assert (again["start"], again["goal"]) == (dist.task(17).params["start"], dist.task(17).params["goal"])
    assert GridMazes(wall_prob=1.0).task(0).params["walls"].sum() == 62  # only start and goal free: adjacent


def test_rules_walls_edges_goal_and_time_limit():
    env = GridMazeEnv(WALLS, START, GOAL, max_episode_steps=13)
    obs, _ = env.reset(seed=0)
    assert agent_cell(obs) == START
    for action, cell in [(UP, (0, 0)), (LEFT, (0, 0)), (RIGHT, (0, 1)), (RIGHT, (0, 1)), (DOWN, (1, 1))]:
        obs, reward, terminated, truncated, _ = env.step(action)  # up/left: edge, second right: wall
        assert agent_cell(obs) == cell and reward == 0.0 and not terminated and not truncated
    path = [DOWN, DOWN, RIGHT, DOWN, RIGHT, RIGHT, UP]  # (2,1) (3,1) (3,2) (4,2) (4,3) (4,4) (3,4)=G
    for action in path[:-1]:
        assert env.step(action)[1:3] == (0.0, False)
    obs, reward, terminated, truncated, _ = env.step(path[-1])
    assert reward == 1.0 and terminated and not truncated and agent_cell(obs) == GOAL
    assert obs[GOAL][1] == 255 and obs[GOAL][2] == 255
    obs, _ = env.reset()
    assert agent_cell(obs) == START  # every episode starts at S
    for t in range(13):
        _, _, terminated, truncated, _ = env.step(UP)
        assert truncated == (t == 12) and not terminated


def test_observation_format():
    env = GridMazeEnv(WALLS, START, GOAL)
    assert env.observation_space.shape == (5, 5, 3) and env.observation_space.dtype == np.uint8
    obs, _ = env.reset()
    assert obs.dtype == np.uint8 and set(np.unique(obs)) == {0, 255}
    np.testing.assert_array_equal(obs[:, :, 0] == 255, WALLS)
    assert np.argwhere(obs[:, :, 1] == 255).tolist() == [list(GOAL)]
    assert np.argwhere(obs[:, :, 2] == 255).tolist() == [list(START)]
    after = env.step(DOWN)[0]
    assert agent_cell(obs) == START and agent_cell(after) == (1, 0)  # each step returns a new array
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"start": (1, 0)})
    frame = GridMazeEnv(WALLS, START, GOAL, render_mode="rgb_array")
    frame.reset()
    assert frame.render().shape == (80, 80, 3)


def test_observation_at_and_free_cells():
    dist = GridMazes()
    task = dist.task(4)
    env = task.make_env()
    cells, batch = GridMazes.free_cell_observations(task)
    walls = task.params["walls"]
    assert len(cells) == (~walls).sum() and batch.shape == (len(cells), 8, 8, 3)
    for cell, obs in zip(cells, batch):
        expected, _ = env.reset(options={"agent_pos": tuple(cell)})
        np.testing.assert_array_equal(GridMazes.observation_at(task, tuple(cell)), expected)
        np.testing.assert_array_equal(obs, expected)
    wall = tuple(np.argwhere(walls)[0])
    with pytest.raises(ValueError, match="free cell"):
        GridMazes.observation_at(task, wall)
    with pytest.raises(ValueError, match="free cell"):
        env.reset(options={"agent_pos": wall})


def value_iteration(env, gamma, sweeps=500):
    """V* by value iteration over the env's own transitions (reset at a cell, take an action, read the result)."""
    size = env.unwrapped.size
    free = [tuple(c) for c in np.argwhere(~env.unwrapped.walls)]
    model = {}
    for cell in free:
        for action in range(4):
            env.reset(options={"agent_pos": cell})
            obs, reward, terminated, _, _ = env.step(action)
            model[cell, action] = (agent_cell(obs), reward, terminated)
    values = np.zeros((size, size))
    for _ in range(sweeps):
        new = np.zeros_like(values)
        for cell in free:
            if cell == env.unwrapped.goal:
                continue  # terminal
            new[cell] = max(r + (0.0 if done else gamma * values[nxt]) for nxt, r, done in
                            (model[cell, a] for a in range(4)))
        if np.array_equal(new, values):
            break
        values = new
    return values


def test_optimal_values_match_value_iteration():
    dist = GridMazes(gamma=0.99)
    unreachable_seen = False
    for k in range(8):
        task = dist.task(k)
        v_star = GridMazes.optimal_values(task)
        np.testing.assert_allclose(v_star, value_iteration(task.make_env(), 0.99), rtol=0, atol=1e-12)
        assert v_star[task.params["goal"]] == 0.0 and np.all(v_star[task.params["walls"]] == 0.0)
        cut_off = (v_star == 0) & ~task.params["walls"]
        cut_off[task.params["goal"]] = False
        unreachable_seen |= bool(cut_off.any())
    assert unreachable_seen  # some maps have free cells cut off from the goal, and V* is 0 there
    hand = Task(GridMazes(size=5, gamma=0.9), 0, {"walls": WALLS, "start": START, "goal": GOAL})
    v = GridMazes.optimal_values(hand)
    assert v[4, 4] == 1.0 and v[2, 4] == 1.0 and v[3, 4] == 0.0  # d = 1, 1, 0 (goal)
    assert v[0, 0] == pytest.approx(0.9**8) and v[0, 3] == pytest.approx(0.9**3)  # d = 9, 4


def test_vec_env_equals_dummy_vec_env():
    dist = GridMazes(max_episode_steps=15)
    tasks = dist.sample(8, seed=0)
    fast = dist.make_vec_env(tasks)
    ref = TaskSampler.make_vec_env(dist, tasks)  # DummyVecEnv of Monitor(GridMazeEnv)
    assert isinstance(fast, GridMazesVecEnv) and isinstance(ref, DummyVecEnv)
    assert fast.observation_space == ref.observation_space and fast.action_space == ref.action_space
    fast.seed(3)
    ref.seed(3)
    np.testing.assert_array_equal(fast.reset(), ref.reset())
    rng = np.random.default_rng(0)
    n_goal = n_truncated = 0
    for _ in range(300):
        actions = rng.integers(4, size=8)
        obs_r, rew_r, done_r, infos_r = ref.step(actions)
        obs_f, rew_f, done_f, infos_f = fast.step(actions)
        np.testing.assert_array_equal(obs_f, obs_r)
        np.testing.assert_array_equal(rew_f, rew_r)
        np.testing.assert_array_equal(done_f, done_r)
        assert obs_f.dtype == obs_r.dtype == np.uint8 and rew_f.dtype == rew_r.dtype
        for info_r, info_f in zip(infos_r, infos_f):
            assert info_f["TimeLimit.truncated"] == info_r["TimeLimit.truncated"]
            assert info_f.keys() == info_r.keys()
            if "terminal_observation" in info_r:
                np.testing.assert_array_equal(info_f["terminal_observation"], info_r["terminal_observation"])
                assert info_f["episode"]["r"] == info_r["episode"]["r"]
                assert info_f["episode"]["l"] == info_r["episode"]["l"]
        n_goal += int(rew_r.sum())
        n_truncated += sum(info["TimeLimit.truncated"] for info in infos_r)
    assert n_goal > 5 and n_truncated > 5  # both kinds of episode end were compared


def test_splits_disjoint_and_param_key():
    train, test = GridMazes().split(100, 40, seed=0)
    keys = {GridMazes()._param_key(t.params) for t in list(train) + list(test)}
    assert len(keys) == 140
    assert not {t.index for t in train} & {t.index for t in test}
    # 2x2 maps repeat: different indices with the same map are the same task
    tiny = GridMazes(size=2)
    keys = [tiny._param_key(tiny.task(k).params) for k in range(200)]
    first = {}
    for k, key in enumerate(keys):
        first.setdefault(key, k)
    same = next(k for k, key in enumerate(keys) if first[key] != k)
    np.testing.assert_array_equal(tiny.task(same).params["walls"], tiny.task(first[keys[same]]).params["walls"])
    assert len(set(keys)) < 44  # 44 solvable 2x2 maps exist
    train, test = tiny.split(30, 10, seed=0)
    assert len({tiny._param_key(t.params) for t in list(train) + list(test)}) == 40
    with pytest.raises(ValueError, match="distinct tasks"):
        tiny.split(40, 10, seed=0)


@pytest.mark.parametrize("size, bound", [(2, 48), (3, 9216)])
def test_impossible_split_is_refused_at_once(size, bound):
    start = time.perf_counter()
    with pytest.raises(ValueError, match=f"at most {bound} distinct tasks, cannot draw 10010"):
        GridMazes(size=size).split(10_000, 10, seed=0)
    assert time.perf_counter() - start < 1.0


def test_distinct_map_bound_holds():
    from itertools import product

    from sb3_metashape.tasks.mazes import goal_distances

    tiny = GridMazes(size=2)
    solvable = 0
    for pattern in product([False, True], repeat=4):
        walls = np.array(pattern).reshape(2, 2)
        for start, goal in product(np.argwhere(~walls), repeat=2):
            solvable += tuple(start) != tuple(goal) and goal_distances(walls, tuple(goal))[tuple(start)] > 0
    assert solvable == 44 <= tiny._max_distinct_tasks() == 48
    assert GridMazes(size=3, wall_prob=0.0)._max_distinct_tasks() == 72  # no walls: only start and goal vary
    start = time.perf_counter()
    with pytest.raises(ValueError, match="found only 44 distinct tasks"):  # below the bound, above the maps
        tiny.split(40, 5, seed=0)
    assert time.perf_counter() - start < 5.0


def test_check_env():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(GridMazes().task(0).make_env())
        check_env(GridMazeEnv(WALLS, START, GOAL, render_mode="rgb_array"), skip_render_check=False)
    only_nature_cnn = {"The minimal resolution for an image is 36x36 for the default `CnnPolicy`"}
    assert {str(w.message).split(".")[0] for w in caught} == only_nature_cnn


def test_potentials():
    env = GridMazeEnv(WALLS, START, GOAL)
    obs = np.stack([env.reset(options={"agent_pos": cell})[0] for cell in [(0, 0), (3, 4), (1, 3), (4, 4)]])
    np.testing.assert_allclose(manhattan_potential(obs), [-7 / 8, 0.0, -3 / 8, -1 / 8], rtol=1e-6)
    expected = np.array([-5.0, 0.0, -np.sqrt(5), -1.0]) / (4 * np.sqrt(2))
    np.testing.assert_allclose(euclidean_potential(obs), expected, rtol=1e-6)
    assert manhattan_potential(obs).dtype == np.float32 and manhattan_potential(obs).shape == (4,)
    np.testing.assert_allclose(manhattan_potential(obs / 255.0), manhattan_potential(obs))  # normalised floats
    corners = np.zeros((1, 8, 8, 3), dtype=np.uint8)
    corners[0, 0, 0, 2] = corners[0, 7, 7, 1] = 255
    assert manhattan_potential(corners)[0] == -1.0 and euclidean_potential(corners)[0] == pytest.approx(-1.0)
    _, batch = GridMazes.free_cell_observations(GridMazes().task(1))
    assert np.all((manhattan_potential(batch) >= -1) & (manhattan_potential(batch) <= 0))
    with pytest.raises(ValueError, match="channel-last"):
        manhattan_potential(obs[0])


def test_maze_cnn_shapes_and_checks():
    space = GridMazes().observation_space
    chw = gym.spaces.Box(0, 255, (3, 8, 8), np.uint8)
    cnn = MazeCNN(chw)
    out = cnn(th.rand(5, 3, 8, 8))
    assert out.shape == (5, 256) and cnn.features_dim == 256 and th.all(out >= 0)
    assert MazeCNN(chw, features_dim=64, channels=(16,))(th.rand(2, 3, 8, 8)).shape == (2, 64)
    floats = gym.spaces.Box(0.0, 1.0, (3, 8, 8), np.float32)
    assert MazeCNN(floats, normalized_image=True)(th.rand(1, 3, 8, 8)).shape == (1, 256)
    with pytest.raises(ValueError, match="channel-first"):
        MazeCNN(space)
    with pytest.raises(ValueError, match="image"):
        MazeCNN(floats)


def test_dqn_cnn_policy_trains_on_mazes():
    dist = GridMazes(max_episode_steps=30)
    venv = dist.make_vec_env(dist.sample(4, seed=0))
    model = DQN("CnnPolicy", venv, policy_kwargs=GridMazes.policy_kwargs, buffer_size=1000, learning_starts=100,
                train_freq=4, target_update_interval=100, seed=0)
    assert isinstance(model.q_net.features_extractor, MazeCNN)
    before = [p.detach().clone() for p in model.q_net.parameters()]
    model.learn(400)
    assert model.num_timesteps == 400 and len(model.ep_info_buffer) >= 12  # 100 steps of 4 envs, episodes <= 30
    assert all(not th.equal(b, p) for b, p in zip(before, model.q_net.parameters()))  # every layer was trained
    actions, _ = model.predict(venv.reset(), deterministic=True)
    assert actions.shape == (4,) and set(actions.tolist()) <= {0, 1, 2, 3}


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"size": 1}, "size"),
        ({"size": 2.5}, "size"),
        ({"wall_prob": -0.1}, "wall_prob"),
        ({"wall_prob": 1.5}, "wall_prob"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"gamma": 0.0}, "gamma"),
    ],
)
def test_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GridMazes(**kwargs)


def test_bad_env_parameters():
    with pytest.raises(ValueError, match="free cell"):
        GridMazeEnv(WALLS, (0, 2), GOAL)  # start on a wall
    with pytest.raises(ValueError, match="free cell"):
        GridMazeEnv(WALLS, START, (5, 0))
    with pytest.raises(ValueError, match="differ"):
        GridMazeEnv(WALLS, START, START)
    with pytest.raises(ValueError, match="square"):
        GridMazeEnv(WALLS[:, :4], START, GOAL)
    with pytest.raises(ValueError, match="render_mode"):
        GridMazeEnv(WALLS, START, GOAL, render_mode="human")
    env = GridMazeEnv(WALLS, START, GOAL)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset()
    with pytest.raises(ValueError, match="action"):
        env.step(4)
    with pytest.raises(ValueError, match="same n"):
        GridMazesVecEnv(WALLS[None], [START, START], [GOAL])


def test_random_start_draws_reachable_cells_and_vec_env_matches():
    from sb3_metashape.tasks.mazes import start_cells

    mazes = GridMazes(random_start=True)
    tasks = mazes.sample(3, seed=1)
    env = mazes.make_env(tasks[0])
    starts = set()
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        starts.add(int(np.argmax(obs[..., 2])))
    allowed = set(start_cells(tasks[0].params["walls"], tasks[0].params["goal"]).tolist())
    assert starts <= allowed and len(starts) > 5
    venv = mazes.make_vec_env(tasks)
    venv.seed(7)
    vec_obs = venv.reset()
    for i, task in enumerate(tasks):
        single, _ = mazes.make_env(task).reset(seed=7 + i)
        assert np.array_equal(single, vec_obs[i])
