"""CoinRunLevels: Procgen CoinRun levels as tasks, behind an SB3 VecEnv and a gymnasium env."""

import warnings

import numpy as np
import pytest

pytest.importorskip("procgen")

from gymnasium import spaces  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from procgen import ProcgenGym3Env  # noqa: E402
from stable_baselines3 import DQN  # noqa: E402
from stable_baselines3.common.vec_env import VecTransposeImage  # noqa: E402

from sb3_metashape.tasks import CoinRunLevels  # noqa: E402
from sb3_metashape.tasks.coinrun import CoinRunEnv, CoinRunVecEnv, _without_timeout  # noqa: E402

LEFT, RIGHT_UP = 1, 8
# With RIGHT_UP held from the start (easy mode), level 4 reaches the coin at step 48 and level 1 dies at step 31.
COIN_LEVEL, COIN_STEP = 4, 48
DEATH_LEVEL, DEATH_STEP = 1, 31


def run(env: CoinRunVecEnv, action: int, steps: int) -> list[tuple]:
    """``steps`` steps of ``action`` in every env: the list of ``(obs, rewards, dones, infos)``."""
    return [env.step(np.full(env.num_envs, action)) for _ in range(steps)]


def test_spaces_and_policy_kwargs():
    dist = CoinRunLevels()
    assert dist.observation_space == spaces.Box(0, 255, (64, 64, 3), np.uint8)
    assert dist.action_space == spaces.Discrete(15)
    assert CoinRunLevels.policy_kwargs == {}
    assert dist.name == "coinrun-easy" and dist.task(7).task_id == "coinrun-easy/7"
    assert dist.task(7).params == {"level": 7}
    env = dist.make_vec_env(dist.sample(2, seed=0))
    obs = env.reset()
    assert env.observation_space == dist.observation_space and env.action_space == dist.action_space
    assert obs.shape == (2, 64, 64, 3) and obs.dtype == np.uint8
    env.close()


@pytest.mark.parametrize("mode", ["extreme", "memory", "exploration", "medium"])
def test_bad_distribution_mode_names_the_valid_modes(mode):
    with pytest.raises(ValueError, match=r"one of \('easy', 'hard'\).*" + mode):
        CoinRunLevels(distribution_mode=mode)
    with pytest.raises(ValueError, match="easy"):
        CoinRunVecEnv([0], distribution_mode=mode)


def test_bad_options_raise():
    with pytest.raises(ValueError, match="procgen_options"):
        CoinRunLevels(procgen_options={"num_levels": 5})
    with pytest.raises(ValueError, match="max_episode_steps"):
        CoinRunLevels(max_episode_steps=0)
    with pytest.raises(ValueError, match="levels must lie"):
        CoinRunVecEnv([2**31 - 1])
    with pytest.raises(RuntimeError, match="timeout"):
        _without_timeout(bytes(64), 5)


def test_same_level_same_first_frame_and_levels_differ():
    env = CoinRunVecEnv([3, 3, 7])
    obs = env.reset()
    np.testing.assert_array_equal(obs[0], obs[1])
    assert (obs[0] != obs[2]).any()
    np.testing.assert_array_equal(CoinRunEnv(3).reset()[0], obs[0])
    frames = CoinRunVecEnv(list(range(20))).reset().reshape(20, -1)
    assert len(np.unique(frames, axis=0)) == 20
    env.close()


def test_meta_test_levels_are_never_meta_train_levels():
    train, test = CoinRunLevels().split(2000, 1000, seed=0)
    train_levels = {t.params["level"] for t in train}
    test_levels = {t.params["level"] for t in test}
    assert len(train_levels) == 2000 and len(test_levels) == 1000
    assert not train_levels & test_levels
    assert [t.index for t in CoinRunLevels().split(2000, 1000, seed=0)[1]] == [t.index for t in test]


def test_reset_restores_the_first_frame_and_replays_the_level():
    env = CoinRunVecEnv([COIN_LEVEL])
    first = env.reset()
    trajectory = [obs for obs, *_ in run(env, RIGHT_UP, 20)]
    assert (trajectory[-1] != first).any()
    np.testing.assert_array_equal(env.reset(), first)
    for expected, (obs, *_) in zip(trajectory, run(env, RIGHT_UP, 20)):
        np.testing.assert_array_equal(obs, expected)
    env.close()


def test_time_limit_truncates_with_the_true_last_frame():
    """Steps 1-999 match raw procgen exactly; step 1000 (procgen's own limit) truncates, keeping the last frame."""
    env = CoinRunVecEnv([COIN_LEVEL])
    first = env.reset()[0]
    raw = ProcgenGym3Env(num=1, env_name="coinrun", num_levels=1, start_level=COIN_LEVEL, distribution_mode="easy")
    for t in range(1, 1001):  # LEFT against the start wall: safe, and the agent faces left unlike the first frame
        obs, rewards, dones, infos = env.step(np.array([LEFT]))
        raw.act(np.array([LEFT], dtype=np.int32))
        _, raw_ob, raw_first = raw.observe()
        assert bool(raw_first[0]) == (t == 1000) == bool(dones[0])
        if t < 1000:
            np.testing.assert_array_equal(obs[0], raw_ob["rgb"][0])
    info = infos[0]
    assert info["TimeLimit.truncated"] is True and info["is_success"] is False
    assert info["episode"]["r"] == 0.0 and info["episode"]["l"] == 1000
    assert (info["terminal_observation"] != first).any()
    np.testing.assert_array_equal(obs[0], first)
    env.close()
    raw.close()


def test_terminal_observation_of_a_truncation_is_the_frame_the_episode_ended_on():
    short, long = CoinRunVecEnv([COIN_LEVEL], max_episode_steps=20), CoinRunVecEnv([COIN_LEVEL])
    first = short.reset()[0]
    long.reset()
    *_, (obs, _, dones, infos) = run(short, RIGHT_UP, 20)
    long_obs = run(long, RIGHT_UP, 20)[-1][0]
    assert dones[0] and infos[0]["TimeLimit.truncated"] is True and infos[0]["episode"]["l"] == 20
    np.testing.assert_array_equal(infos[0]["terminal_observation"], long_obs[0])
    assert (long_obs[0] != first).any()
    np.testing.assert_array_equal(obs[0], first)
    short.close()
    long.close()


def test_coin_gives_10_and_terminates():
    env = CoinRunVecEnv([COIN_LEVEL])
    first = env.reset()[0]
    steps = run(env, RIGHT_UP, COIN_STEP)
    assert not any(dones[0] for _, _, dones, _ in steps[:-1])
    obs, rewards, dones, infos = steps[-1]
    assert dones[0] and rewards[0] == 10.0 and rewards.dtype == np.float32
    info = infos[0]
    assert info["TimeLimit.truncated"] is False and info["is_success"] is True
    assert info["episode"]["r"] == 10.0 and info["episode"]["l"] == COIN_STEP
    # the frame the coin was reached on is never rendered: the terminal observation is the one before it
    np.testing.assert_array_equal(info["terminal_observation"], steps[-2][0][0])
    np.testing.assert_array_equal(obs[0], first)
    env.close()


def test_death_terminates_without_success():
    env = CoinRunVecEnv([DEATH_LEVEL], monitor=False)
    env.reset()
    obs, rewards, dones, infos = run(env, RIGHT_UP, DEATH_STEP)[-1]
    assert dones[0] and rewards[0] == 0.0
    assert infos[0]["TimeLimit.truncated"] is False and infos[0]["is_success"] is False
    assert "episode" not in infos[0]
    env.close()


def test_each_env_stays_on_its_level_across_episodes():
    levels = [DEATH_LEVEL, COIN_LEVEL, 10]
    env = CoinRunVecEnv(levels)
    vec_frames = [env.reset()] + [obs for obs, *_ in run(env, RIGHT_UP, 130)]
    for i, level in enumerate(levels):
        single = CoinRunEnv(level)
        frames = [single.reset()[0]]
        ends = 0
        for _ in range(130):
            obs, _, terminated, truncated, _ = single.step(RIGHT_UP)
            if terminated or truncated:
                obs, ends = single.reset()[0], ends + 1
            frames.append(obs)
        assert ends >= 1
        np.testing.assert_array_equal(np.stack(frames), np.stack(vec_frames)[:, i])
        single.close()
    env.close()


def test_gymnasium_env():
    env = CoinRunLevels().task(COIN_LEVEL).make_env()
    assert isinstance(env, CoinRunEnv) and env.level == COIN_LEVEL
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no spec, cannot test render modes"
        check_env(env)
    env.reset()
    for _ in range(COIN_STEP - 1):
        assert env.step(RIGHT_UP)[1:4] == (0.0, False, False)
    obs, reward, terminated, truncated, info = env.step(RIGHT_UP)
    assert (reward, terminated, truncated, info) == (10.0, True, False, {"is_success": True})
    assert obs.shape == (64, 64, 3)
    env.close()


def test_dqn_cnn_policy_learns():
    dist = CoinRunLevels(max_episode_steps=50)
    env = dist.make_vec_env(dist.sample(4, seed=0))
    model = DQN("CnnPolicy", env, buffer_size=500, learning_starts=100, batch_size=8, train_freq=1, seed=0)
    assert isinstance(model.get_env(), VecTransposeImage)
    model.learn(200)
    assert model.num_timesteps == 200 and model._n_updates > 0
    episodes = list(model.ep_info_buffer)
    assert len(episodes) >= 4 and all(1 <= ep["l"] <= 50 for ep in episodes)
    assert len(model.ep_success_buffer) == len(episodes)
    buffer = model.replay_buffer
    assert buffer.timeouts[: buffer.pos].sum() == sum(ep["l"] == 50 and ep["r"] == 0 for ep in episodes)
    env.close()
