"""CartPoles / ContinuousCartPoles: pole lengths, dynamics, the array VecEnv and SB3 compatibility."""

import warnings

import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from stable_baselines3 import DQN
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_metashape.tasks import CartPoles, ContinuousCartPoles, TaskSampler
from sb3_metashape.tasks.cartpoles import CartPolesVecEnv, ContinuousCartPoleEnv, PoleLengthCartPoleEnv


def rollout(env, actions, seed):
    """Observations, rewards and terminated flags of ``actions`` from ``reset(seed)``, stopping at episode end."""
    obs, _ = env.reset(seed=seed)
    trajectory = [obs]
    rewards, terminated = [], False
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(a)
        trajectory.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            break
    return np.array(trajectory), np.array(rewards), terminated


def test_pole_length_is_full_length():
    dist = CartPoles()
    task = dist.task(7)
    length = task.params["pole_length"]
    assert 0.25 <= length <= 5.0
    env = task.make_env().unwrapped
    assert env.pole_length == length
    assert env.length == pytest.approx(length / 2)
    assert env.polemass_length == pytest.approx(env.masspole * length / 2)
    stock = CartPoleEnv()
    assert PoleLengthCartPoleEnv(1.0).length == stock.length
    assert PoleLengthCartPoleEnv(1.0).polemass_length == stock.polemass_length


def test_lengths_are_uniform_and_deterministic():
    dist = CartPoles(pole_length_range=(1.0, 3.0))
    lengths = np.array([dist.task(k).params["pole_length"] for k in range(2000)])
    assert lengths.min() >= 1.0 and lengths.max() <= 3.0
    assert lengths.mean() == pytest.approx(2.0, abs=0.05)
    assert np.histogram(lengths, bins=4, range=(1, 3))[0].min() > 400  # roughly 500 per bin
    assert CartPoles(pole_length_range=(1.0, 3.0)).task(11).params == dist.task(11).params
    assert dist.task(11).task_id == "cartpoles/11"


def test_longer_pole_falls_more_slowly():
    actions = [1] * 500
    steps = [len(rollout(PoleLengthCartPoleEnv(length), actions, seed=0)[1]) for length in (0.25, 1.0, 5.0)]
    assert steps[0] < steps[1] < steps[2]
    # same start state, different pole: the angle differs after one step already
    traj_short, _, _ = rollout(PoleLengthCartPoleEnv(0.25), [1], seed=0)
    traj_long, _, _ = rollout(PoleLengthCartPoleEnv(5.0), [1], seed=0)
    np.testing.assert_array_equal(traj_short[0], traj_long[0])
    assert abs(traj_short[1, 3]) > abs(traj_long[1, 3])  # short pole: larger angular velocity


def test_same_task_same_env():
    actions = np.random.default_rng(0).integers(2, size=300)
    a = CartPoles().task(42).make_env()
    b = CartPoles().task(42).make_env()
    for seed in (0, 1):
        ta, ra, _ = rollout(a, actions, seed)
        tb, rb, _ = rollout(b, actions, seed)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(ra, rb)


def test_time_limit():
    env = CartPoles(pole_length_range=(5.0, 5.0), max_episode_steps=7).task(0).make_env()
    env.reset(seed=0)
    for t in range(7):
        _, _, terminated, truncated, _ = env.step(t % 2)
    assert not terminated and truncated
    assert CartPoles().task(0).make_env()._max_episode_steps == 500


def test_continuous_same_tasks_and_unit_actions_match_discrete():
    discrete, continuous = CartPoles(), ContinuousCartPoles()
    for k in (0, 5, 99):
        assert continuous.task(k).params == discrete.task(k).params
    assert continuous.task(5).task_id != discrete.task(5).task_id
    actions = np.random.default_rng(1).integers(2, size=500)
    env_d, env_c = discrete.task(5).make_env(), continuous.task(5).make_env()
    td, rd, termd = rollout(env_d, actions, seed=3)
    tc, rc, termc = rollout(env_c, [np.array([2.0 * a - 1.0], dtype=np.float32) for a in actions], seed=3)
    np.testing.assert_array_equal(td, tc)
    np.testing.assert_array_equal(rd, rc)
    assert termd == termc and len(td) > 5


def test_continuous_force_scaling_and_clipping():
    half = CartPoleEnv()
    half.length = 0.5  # pole_length 1.0
    half.force_mag = 5.0
    full = ContinuousCartPoleEnv(1.0)
    traj_half, _, _ = rollout(half, [1] * 10, seed=0)
    traj_cont, _, _ = rollout(full, [np.array([0.5], dtype=np.float32)] * 10, seed=0)
    np.testing.assert_allclose(traj_cont, traj_half, rtol=0, atol=1e-7)
    traj_clip, _, _ = rollout(ContinuousCartPoleEnv(1.0), [np.array([7.0], dtype=np.float32)] * 10, seed=0)
    traj_one, _, _ = rollout(ContinuousCartPoleEnv(1.0), [np.array([1.0], dtype=np.float32)] * 10, seed=0)
    np.testing.assert_array_equal(traj_clip, traj_one)
    assert full.action_space.shape == (1,) and full.action_space.dtype == np.float32
    assert full.action_space.low[0] == -1.0 and full.action_space.high[0] == 1.0


@pytest.mark.parametrize("dist", [CartPoles(), ContinuousCartPoles()], ids=["discrete", "continuous"])
def test_check_env(dist):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(dist.task(3).make_env())


def assert_same_step(ref, fast):
    """Same obs, rewards, dones and infos (terminal_observation, TimeLimit.truncated, episode r/l)."""
    (obs_r, rew_r, done_r, infos_r), (obs_f, rew_f, done_f, infos_f) = ref, fast
    np.testing.assert_array_equal(obs_f, obs_r)
    np.testing.assert_array_equal(rew_f, rew_r)
    np.testing.assert_array_equal(done_f, done_r)
    assert obs_f.dtype == obs_r.dtype and rew_f.dtype == rew_r.dtype and done_f.dtype == done_r.dtype
    for info_r, info_f in zip(infos_r, infos_f):
        assert info_f["TimeLimit.truncated"] == info_r["TimeLimit.truncated"]
        assert ("terminal_observation" in info_f) == ("terminal_observation" in info_r)
        if "terminal_observation" in info_r:
            np.testing.assert_array_equal(info_f["terminal_observation"], info_r["terminal_observation"])
        assert ("episode" in info_f) == ("episode" in info_r)
        if "episode" in info_r:
            assert info_f["episode"]["r"] == info_r["episode"]["r"]
            assert info_f["episode"]["l"] == info_r["episode"]["l"]


@pytest.mark.parametrize("continuous", [False, True])
def test_vec_env_equals_dummy_vec_env(continuous):
    dist = (ContinuousCartPoles if continuous else CartPoles)(max_episode_steps=30)
    tasks = dist.sample(6, seed=0)
    fast = dist.make_vec_env(tasks)
    ref = TaskSampler.make_vec_env(dist, tasks)  # DummyVecEnv of Monitor(gymnasium env)
    assert isinstance(fast, CartPolesVecEnv) and isinstance(ref, DummyVecEnv)
    assert fast.observation_space == ref.observation_space and fast.action_space == ref.action_space
    np.testing.assert_array_equal(fast.pole_lengths, [t.params["pole_length"] for t in tasks])
    assert fast.seed(123) == ref.seed(123)
    np.testing.assert_array_equal(fast.reset(), ref.reset())
    rng = np.random.default_rng(0)
    n_done = n_truncated = 0
    for _ in range(200):
        if continuous:
            actions = rng.choice([-1.0, 1.0, 0.3, 4.0], size=(6, 1)).astype(np.float32)
        else:
            actions = rng.integers(2, size=6)
        step_ref, step_fast = ref.step(actions), fast.step(actions)
        assert_same_step(step_ref, step_fast)
        n_done += step_ref[2].sum()
        n_truncated += sum(info["TimeLimit.truncated"] for info in step_ref[3])
    assert n_done > 20 and n_truncated > 0 and n_done > n_truncated  # both kinds of episode end were compared


def test_vec_env_seeding():
    dist = CartPoles()
    tasks = dist.sample(3, seed=1)
    venv = dist.make_vec_env(tasks)
    venv.seed(5)
    first = venv.reset()
    np.testing.assert_array_equal(first[1], tasks[1].make_env().reset(seed=6)[0])
    venv.seed(5)
    np.testing.assert_array_equal(venv.reset(), first)
    assert not np.array_equal(venv.reset(), first)  # unseeded reset continues the generators
    assert venv.env_is_wrapped(Monitor) == [True] * 3
    assert dist.make_vec_env(dist.sample(3, seed=1), monitor=False).env_is_wrapped(Monitor) == [False] * 3
    with pytest.raises(ValueError, match="0 or 1"):
        venv.step(np.array([0, 1, 2]))


def test_dqn_learns_with_vec_env_and_fills_ep_info_buffer():
    dist = CartPoles(max_episode_steps=50)
    venv = dist.make_vec_env(dist.sample(4, seed=0))
    model = DQN("MlpPolicy", venv, policy_kwargs=dist.policy_kwargs, learning_starts=50, buffer_size=1000, seed=0)
    model.learn(400)
    assert model.num_timesteps == 400
    assert len(model.ep_info_buffer) > 5
    assert all(1 <= ep["l"] <= 50 and ep["r"] == ep["l"] for ep in model.ep_info_buffer)
    assert [layer.out_features for layer in model.q_net.q_net if hasattr(layer, "out_features")] == [32, 32, 2]


def test_splits_disjoint():
    train, test = CartPoles().split(500, 40, seed=0)
    assert len(train) == 500 and len(test) == 40
    lengths_train = {t.params["pole_length"] for t in train}
    lengths_test = {t.params["pole_length"] for t in test}
    assert len(lengths_train) == 500 and not lengths_train & lengths_test
    again = CartPoles().split(500, 40, seed=0)[1]
    assert [t.index for t in again] == [t.index for t in test]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"pole_length_range": (2.0, 1.0)}, "low <= high"),
        ({"pole_length_range": (-1.0, 1.0)}, "0 < low"),
        ({"pole_length_range": (0.0, 1.0)}, "0 < low"),
        ({"pole_length_range": (1.0,)}, "low, high"),
        ({"pole_length_range": (1.0, float("inf"))}, "0 < low"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"gamma": 1.5}, "gamma"),
    ],
)
def test_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CartPoles(**kwargs)


def test_bad_env_parameters():
    with pytest.raises(ValueError, match="positive"):
        PoleLengthCartPoleEnv(-0.5)
    with pytest.raises(ValueError, match="render_mode"):
        ContinuousCartPoleEnv(1.0, render_mode="ascii")
    with pytest.raises(ValueError, match="positive"):
        CartPolesVecEnv([1.0, 0.0])
    with pytest.raises(ValueError, match="at least one"):
        CartPolesVecEnv([])
    with pytest.raises(ValueError, match="task index"):
        CartPoles().task(-1)
    with pytest.raises(ValueError, match="n_train"):
        CartPoles().split(0, 5, seed=0)
    single = CartPoles(pole_length_range=(1.0, 1.0))  # a valid one-task distribution
    assert single.task(3).params["pole_length"] == 1.0
    with pytest.raises(ValueError, match="distinct tasks"):
        single.split(5, 1, seed=0)
