"""PotentialShapingWrapper / VecPotentialShaping: Definition 1 arithmetic, auto-reset, original rewards, wrapper order
(Monitor, VecMonitor, VecNormalize) with SB3 DQN, policy invariance (Ng et al. 1999) and Theorem 1 on tabular MDPs."""

from __future__ import annotations

import csv
import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize, is_vecenv_wrapped

from sb3_metashape.shaping.potentials import RandomNetworkPotential
from sb3_metashape.shaping.prior import PriorFileError
from sb3_metashape.shaping.wrappers import (
    OuterEpisodeStatisticsWarning,
    PotentialShapingWrapper,
    VecPotentialShaping,
    shaped_reward,
)

GOAL = 4


class ChainEnv(gym.Env):
    """Positions ``0..GOAL`` on a line; action 1 moves right, 0 left (clipped at 0). Reaching ``GOAL`` terminates
    with reward 1, every other step costs 0.25. The start is ``start``, or drawn from ``0..GOAL-1`` if ``None``."""

    observation_space = spaces.Box(0.0, float(GOAL), (1,), np.float32)
    action_space = spaces.Discrete(2)

    def __init__(self, start: int | None = None) -> None:
        self.start = start
        self.position = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position = self.start if self.start is not None else int(self.np_random.integers(0, GOAL))
        return self._obs(), {}

    def step(self, action):
        self.position = max(0, self.position + (1 if action == 1 else -1))
        terminated = self.position == GOAL
        return self._obs(), 1.0 if terminated else -0.25, terminated, False, {}

    def _obs(self):
        return np.array([self.position], dtype=np.float32)


def chain(start=None, max_steps=3):
    return TimeLimit(ChainEnv(start), max_episode_steps=max_steps)


def linear_phi(obs):
    """``Phi(s) = 0.5 * position + 1`` (exact in binary floating point)."""
    return 0.5 * obs[:, 0] + 1.0


def wavy_phi(obs):
    """A potential with full-precision values, computed per row."""
    return np.sin(1.3 * obs[:, 0].astype(np.float64)) * 2.7 + 0.1 * obs.sum(axis=1)


def cartpole_phi(obs):
    """A large CartPole potential, so that shaped returns differ clearly from episode lengths."""
    return 10.0 * obs[:, 0] + 25.0 * obs[:, 2] + 3.0


class CountingPotential:
    """Records the batch size of every call."""

    def __init__(self, fn):
        self.fn, self.calls = fn, []

    def __call__(self, obs):
        self.calls.append(len(obs))
        return self.fn(obs)


# --- arithmetic --------------------------------------------------------------------------------------------
def test_shaped_reward_definition_1():
    assert shaped_reward(1.0, 2.0, 3.0, False, 0.5) == 1.0 + 0.5 * 3.0 - 2.0
    assert shaped_reward(1.0, 2.0, 3.0, True, 0.5) == 1.0 - 2.0
    batch = shaped_reward(np.array([1.0, 1.0]), np.array([2.0, 2.0]), np.array([3.0, np.nan]),
                          np.array([False, True]), 0.5)
    np.testing.assert_array_equal(batch, [0.5, -1.0])  # NaN Phi(s') at a terminal state is never used


def test_shaped_reward_one_transition_equals_batch_bit_for_bit():
    rng = np.random.default_rng(0)
    r, p, q = rng.normal(size=(3, 1000)) * 10
    t = rng.random(1000) < 0.3
    batch = shaped_reward(r, p, q, t, 0.97)
    single = [shaped_reward(float(r[i]), float(p[i]), float(q[i]), bool(t[i]), 0.97) for i in range(1000)]
    assert all(isinstance(x, float) for x in single)
    np.testing.assert_array_equal(batch, single)


def test_wrapper_exact_arithmetic_terminated_and_truncated():
    env = PotentialShapingWrapper(chain(start=1), linear_phi, gamma=0.5)  # Phi(1..4) = 1.5, 2, 2.5, 3
    env.reset(seed=0)
    steps = [env.step(a) for a in (1, 0, 1)]
    assert [s[1] for s in steps] == [-0.25 + 0.5 * 2.0 - 1.5, -0.25 + 0.5 * 1.5 - 2.0, -0.25 + 0.5 * 2.0 - 1.5]
    assert [s[1] for s in steps] == [-0.75, -1.5, -0.75]  # the last is truncated: Phi(s') = 2 is kept
    assert [(s[2], s[3]) for s in steps] == [(False, False), (False, False), (False, True)]
    assert [s[4]["original_reward"] for s in steps] == [-0.25, -0.25, -0.25]

    env.reset()  # 1 -> 2 -> 3 -> 4: the goal is reached on the last allowed step (terminated and truncated)
    steps = [env.step(1) for _ in range(3)]
    assert [s[1] for s in steps] == [-0.75, -0.25 + 0.5 * 2.5 - 2.0, 1.0 - 2.5]  # terminated: Phi(s') = 0
    assert (steps[-1][2], steps[-1][3]) == (True, True)
    assert steps[-1][4]["original_reward"] == 1.0


def test_vec_exact_arithmetic_with_auto_reset():
    potential = CountingPotential(linear_phi)
    venv = VecPotentialShaping(DummyVecEnv([lambda: chain(start=1), lambda: chain(start=3)]), potential, gamma=0.5)
    obs = venv.reset()
    np.testing.assert_array_equal(obs[:, 0], [1, 3])
    assert potential.calls == [2]

    # env 0 moves right (1 -> 2); env 1 reaches the goal: terminated, auto-reset to 3
    obs, rewards, dones, infos = venv.step(np.array([1, 1]))
    np.testing.assert_array_equal(rewards, [-0.75, 1.0 - 2.5])
    np.testing.assert_array_equal(dones, [False, True])
    assert infos[1]["terminal_observation"][0] == GOAL and obs[1, 0] == 3
    assert [info["original_reward"] for info in infos] == [-0.25, 1.0]
    assert potential.calls == [2, 3]  # one call: 2 next states + 1 new first observation

    # env 1 steps from its *new* first observation (Phi = 2.5, not Phi(goal) = 3 nor 0)
    obs, rewards, dones, infos = venv.step(np.array([0, 0]))
    np.testing.assert_array_equal(rewards, [-0.25 + 0.5 * 1.5 - 2.0, -0.25 + 0.5 * 2.0 - 2.5])

    # env 0 is truncated (3rd step): Phi(terminal observation 2) is kept; the next step starts from Phi(1) again
    obs, rewards, dones, infos = venv.step(np.array([1, 0]))
    np.testing.assert_array_equal(rewards, [-0.25 + 0.5 * 2.0 - 1.5, -0.25 + 0.5 * 1.5 - 2.0])
    np.testing.assert_array_equal(dones, [True, False])
    assert infos[0]["TimeLimit.truncated"] and infos[0]["terminal_observation"][0] == 2 and obs[0, 0] == 1
    obs, rewards, dones, infos = venv.step(np.array([1, 1]))  # env 1: its 3rd step (1 -> 2) is truncated
    np.testing.assert_array_equal(rewards, [-0.25 + 0.5 * 2.0 - 1.5, -0.25 + 0.5 * 2.0 - 1.5])
    np.testing.assert_array_equal(dones, [False, True])
    assert potential.calls == [2, 3, 2, 3, 3]


def _rollout(venv, actions):
    obs = [venv.reset()]
    out = []
    for action in actions:
        o, r, d, infos = venv.step(action)
        obs.append(o)
        out.append((r, d, [i.get("terminal_observation") for i in infos], [i["original_reward"] for i in infos]))
    return obs, out


@pytest.mark.parametrize("case", ["chain-numpy", "chain-prior", "cartpole-prior"])
def test_vec_equals_per_env_wrapper(case):
    """Bit for bit with a numpy potential of each row; a Prior (batches by torch, one observation by numpy) agrees
    to float32 rounding."""
    n_envs, n_steps = 4, 300
    if case.startswith("chain"):
        make, space = (lambda: chain(start=None, max_steps=6)), ChainEnv.observation_space
    else:
        make, space = (lambda: gym.make("CartPole-v1")), gym.make("CartPole-v1").observation_space
    potential = wavy_phi if case == "chain-numpy" else RandomNetworkPotential(space, seed=3, gamma=0.9)
    per_env = DummyVecEnv([lambda: PotentialShapingWrapper(make(), potential, gamma=0.9) for _ in range(n_envs)])
    counting = CountingPotential(potential)
    vec = VecPotentialShaping(DummyVecEnv([make for _ in range(n_envs)]), counting, gamma=0.9)
    per_env.seed(7)
    vec.seed(7)
    actions = np.random.default_rng(0).integers(0, 2, size=(n_steps, n_envs))
    obs_a, out_a = _rollout(per_env, actions)
    obs_b, out_b = _rollout(vec, actions)
    assert len(counting.calls) == 1 + n_steps  # one batched call per reset and per step
    n_done = 0
    for (ra, da, ta, oa), (rb, db, tb, ob) in zip(out_a, out_b):
        if case == "chain-numpy":
            np.testing.assert_array_equal(ra, rb)
        else:
            np.testing.assert_allclose(ra, rb, rtol=1e-5, atol=1e-5)  # float32 rewards of values ~1e-7 apart
        np.testing.assert_array_equal(da, db)
        assert oa == ob
        for x, y in zip(ta, tb):
            assert (x is None and y is None) or np.array_equal(x, y)
        n_done += int(da.sum())
    for a, b in zip(obs_a, obs_b):
        np.testing.assert_array_equal(a, b)
    assert n_done > 20  # many auto-resets were exercised


def test_vec_with_cnn_prior_agrees_with_per_env():
    """The vec wrapper's batch holds up to 2 * n_envs frames (the first observations of auto-reset envs too)."""

    class Frames(gym.Env):
        observation_space = spaces.Box(0, 255, (64, 64, 3), np.uint8)
        action_space = spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return self._frame(), {}

        def step(self, action):
            self.t += 1
            return self._frame(), float(action), self.t % 5 == 0, False, {}

        def _frame(self):
            return self.np_random.integers(0, 256, (64, 64, 3), dtype=np.uint8)

    n_envs = 3
    prior = RandomNetworkPotential(Frames.observation_space, seed=0)
    per_env = DummyVecEnv([lambda: PotentialShapingWrapper(Frames(), prior) for _ in range(n_envs)])
    vec = VecPotentialShaping(DummyVecEnv([Frames for _ in range(n_envs)]), prior)
    per_env.seed(1)
    vec.seed(1)
    actions = np.random.default_rng(1).integers(0, 2, size=(12, n_envs))
    _, out_a = _rollout(per_env, actions)
    _, out_b = _rollout(vec, actions)
    for (ra, da, _, _), (rb, db, _, _) in zip(out_a, out_b):
        np.testing.assert_allclose(ra, rb, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(da, db)
    assert sum(int(da.sum()) for _, da, _, _ in out_a) >= n_envs * 2  # auto-resets


# --- original rewards ------------------------------------------------------------------------------------------
def test_get_original_reward_of_the_wrapper():
    env = PotentialShapingWrapper(chain(start=2, max_steps=5), linear_phi, gamma=0.5)
    assert env.get_original_reward() == 0.0  # before the first step
    env.reset()
    seen = []
    for action in (0, 1, 1, 1):  # 2 -> 1 -> 2 -> 3 -> 4: the goal
        _, shaped, *_, info = env.step(action)
        seen.append((env.get_original_reward(), shaped, info["original_reward"]))
    assert seen == [(-0.25, -0.25 + 0.5 * 1.5 - 2.0, -0.25), (-0.25, -0.25 + 0.5 * 2.0 - 1.5, -0.25),
                    (-0.25, -0.25 + 0.5 * 2.5 - 2.0, -0.25), (1.0, 1.0 - 2.5, 1.0)]
    assert type(env.get_original_reward()) is float
    env.reset()
    assert env.get_original_reward() == 1.0  # the last step's, as VecNormalize's


def test_get_original_reward_of_the_vec_wrapper():
    venv = VecPotentialShaping(DummyVecEnv([lambda: chain(start=1), lambda: chain(start=3)]), linear_phi, gamma=0.5)
    np.testing.assert_array_equal(venv.get_original_reward(), [0.0, 0.0])
    venv.reset()
    _, shaped, _, _ = venv.step(np.array([1, 1]))  # env 1 reaches the goal
    original = venv.get_original_reward()
    assert original.shape == (2,) and original.dtype == np.float32
    np.testing.assert_array_equal(original, [-0.25, 1.0])
    np.testing.assert_array_equal(shaped, [-0.75, 1.0 - 2.5])
    original[:] = 7.0  # a copy, as VecNormalize's
    np.testing.assert_array_equal(venv.get_original_reward(), [-0.25, 1.0])
    venv.step(np.array([0, 0]))
    np.testing.assert_array_equal(venv.get_original_reward(), [-0.25, -0.25])


def test_vec_normalize_outside_the_shaping():
    """VecNormalize outside: the agent learns from normalized shaped rewards; VecNormalize's own
    get_original_reward gives the shaped rewards, the shaping wrapper's the env's."""
    shaping = VecPotentialShaping(DummyVecEnv([lambda: chain(start=1), lambda: chain(start=3)]), linear_phi, 0.5)
    venv = VecNormalize(shaping, norm_obs=False, gamma=0.5)
    venv.reset()
    _, normalized, dones, infos = venv.step(np.array([1, 1]))
    np.testing.assert_array_equal(venv.get_original_reward(), [-0.75, 1.0 - 2.5])
    np.testing.assert_array_equal(shaping.get_original_reward(), [-0.25, 1.0])
    assert not np.allclose(normalized, venv.get_original_reward())
    assert dones[1] and infos[1]["episode"]["r"] == 1.0  # the VecMonitor added inside: the original return


# --- potentials, gamma, spaces -------------------------------------------------------------------------------
def test_prior_gamma_default_override_and_path(tmp_path):
    prior = RandomNetworkPotential(ChainEnv.observation_space, seed=0, gamma=0.8)
    assert PotentialShapingWrapper(chain(), prior).gamma == 0.8
    assert PotentialShapingWrapper(chain(), prior, gamma=0.5).gamma == 0.5
    prior.save(tmp_path / "prior.pt")
    for path in (tmp_path / "prior.pt", str(tmp_path / "prior.pt")):
        env = PotentialShapingWrapper(chain(start=1), path)
        assert env.gamma == 0.8
        env.reset()
        _, reward, *_ = env.step(1)
        p1, p2 = prior(np.array([[1.0], [2.0]], dtype=np.float32))
        assert reward == pytest.approx(-0.25 + 0.8 * p2 - p1, rel=1e-6, abs=1e-6)
    with pytest.raises(FileNotFoundError, match="no prior file"):
        PotentialShapingWrapper(chain(), tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_text("hello")
    with pytest.raises(PriorFileError, match="not an sb3-metashape prior"):
        VecPotentialShaping(DummyVecEnv([chain]), tmp_path / "junk.pt")


@pytest.mark.parametrize("gamma", [0.0, -0.1, 1.0000001, 2.0, math.nan, math.inf])
def test_gamma_outside_unit_interval_is_rejected(gamma):
    with pytest.raises(ValueError, match=r"gamma must lie in \(0, 1\]"):
        PotentialShapingWrapper(chain(), linear_phi, gamma=gamma)
    with pytest.raises(ValueError, match=r"gamma must lie in \(0, 1\]"):
        VecPotentialShaping(DummyVecEnv([chain]), linear_phi, gamma=gamma)


def test_gamma_one_and_required_for_callables():
    assert PotentialShapingWrapper(chain(), linear_phi, gamma=1).gamma == 1.0
    with pytest.raises(ValueError, match="gamma is required"):
        PotentialShapingWrapper(chain(), linear_phi)
    with pytest.raises(ValueError, match="gamma is required"):
        VecPotentialShaping(DummyVecEnv([chain]), linear_phi)
    with pytest.raises(TypeError, match="potential must be"):
        PotentialShapingWrapper(chain(), 3.0, gamma=0.9)


def test_prior_for_another_observation_space_is_rejected():
    prior = RandomNetworkPotential(gym.make("CartPole-v1").observation_space, seed=0)
    with pytest.raises(ValueError, match=r"observation space does not match the prior's: shape \(1,\) != \(4,\)"):
        PotentialShapingWrapper(chain(), prior)
    with pytest.raises(ValueError, match="observation space does not match"):
        VecPotentialShaping(DummyVecEnv([chain]), prior)


def test_bad_potential_values_are_rejected():
    env = PotentialShapingWrapper(chain(start=1), lambda obs: np.full(len(obs), np.nan), gamma=0.9)
    with pytest.raises(ValueError, match="returned nan"):
        env.reset()
    env = PotentialShapingWrapper(chain(start=1), lambda obs: np.zeros(len(obs) + 1), gamma=0.9)
    with pytest.raises(ValueError, match="returned 2 values for 1 observations"):
        env.reset()
    venv = VecPotentialShaping(DummyVecEnv([chain, chain]), lambda obs: np.where(obs[:, 0] > 0, np.inf, 0.0), 0.9)
    venv.seed(0)
    with pytest.raises(ValueError, match="non-finite"):
        for _ in range(5):
            venv.reset()


def test_column_potential_is_accepted():
    env = PotentialShapingWrapper(chain(start=1), lambda obs: linear_phi(obs)[:, None], gamma=0.5)  # shape (n, 1)
    env.reset()
    assert env.step(1)[1] == -0.75


def test_check_env():
    check_env(PotentialShapingWrapper(gym.make("CartPole-v1"),
                                      RandomNetworkPotential(gym.make("CartPole-v1").observation_space, seed=0)))
    check_env(PotentialShapingWrapper(chain(), wavy_phi, gamma=0.99))


# --- Monitor order and SB3 -----------------------------------------------------------------------------------
class ShapedReturns(BaseCallback):
    """Sum of the rewards the agent learned from, per finished episode (env 0)."""

    def __init__(self):
        super().__init__()
        self.returns, self._current = [], 0.0

    def _on_step(self):
        self._current += float(self.locals["rewards"][0])
        if self.locals["dones"][0]:
            self.returns.append(self._current)
            self._current = 0.0
        return True


def _dqn(env):
    return DQN("MlpPolicy", env, learning_starts=100, buffer_size=2_000, seed=0, device="cpu")


def _monitor_rows(path):
    with open(path) as handle:
        handle.readline()  # the '#{"t_start": ...}' header
        return [(float(row["r"]), int(row["l"])) for row in csv.DictReader(handle)]


def test_dqn_logs_original_returns_with_the_monitor_added_inside():
    env = PotentialShapingWrapper(gym.make("CartPole-v1"), cartpole_phi, gamma=0.99)
    assert isinstance(env.env, Monitor)
    model = _dqn(env)
    assert model.get_env().envs[0] is env  # SB3 added no Monitor outside
    shaped = ShapedReturns()
    model.learn(800, callback=shaped)
    assert model._n_updates > 0
    episodes = list(model.ep_info_buffer)
    assert len(episodes) >= 10
    assert all(ep["r"] == ep["l"] for ep in episodes)  # CartPole's original return is the episode length
    assert max(abs(r - ep["l"]) for r, ep in zip(shaped.returns[-len(episodes):], episodes)) > 1.0
    # the agent learned from shaped rewards
    stored = model.replay_buffer.rewards[:800, 0]
    assert not np.all(stored == 1.0)
    returns, lengths = evaluate_policy(model, env, n_eval_episodes=3, return_episode_rewards=True)
    assert returns == lengths  # evaluate_policy reads the inner Monitor too


def test_dqn_and_monitor_file_report_original_returns_with_monitor_inside(tmp_path, recwarn):
    env = PotentialShapingWrapper(Monitor(gym.make("CartPole-v1"), str(tmp_path / "inside")), cartpole_phi, 0.99)
    model = _dqn(env)
    model.learn(600)
    assert not [w for w in recwarn if issubclass(w.category, OuterEpisodeStatisticsWarning)]
    rows = _monitor_rows(tmp_path / "inside.monitor.csv")
    assert len(rows) >= 10 and all(r == length for r, length in rows)
    assert [(ep["r"], ep["l"]) for ep in model.ep_info_buffer] == rows[-len(model.ep_info_buffer):]


@pytest.mark.parametrize("between", [False, True])
def test_monitor_outside_records_shaped_returns_and_warns(tmp_path, between):
    env = PotentialShapingWrapper(gym.make("CartPole-v1"), cartpole_phi, 0.99)
    if between:  # another wrapper between the Monitor and the shaping
        env = gym.wrappers.TimeLimit(env, 300)
    env = Monitor(env, str(tmp_path / "outside"))
    model = _dqn(env)
    with pytest.warns(OuterEpisodeStatisticsWarning, match="SHAPED returns") as caught:
        model.learn(600)
    assert len([w for w in caught if issubclass(w.category, OuterEpisodeStatisticsWarning)]) == 1
    rows = _monitor_rows(tmp_path / "outside.monitor.csv")
    assert len(rows) >= 10 and all(r != length for r, length in rows)  # shaped returns, not episode lengths
    assert [(ep["r"], ep["l"]) for ep in model.ep_info_buffer] == rows[-len(model.ep_info_buffer):]


def test_vec_monitor_outside_records_shaped_returns(tmp_path):
    shaping = VecPotentialShaping(DummyVecEnv([lambda: gym.make("CartPole-v1")] * 2), cartpole_phi, 0.99)
    venv = VecMonitor(shaping, str(tmp_path / "vec"))
    venv.seed(0)
    venv.reset()
    rng = np.random.default_rng(0)
    shaped_sums, original_sums, ends = np.zeros(2), np.zeros(2), []
    for _ in range(300):
        _, rewards, dones, infos = venv.step(rng.integers(0, 2, 2))
        shaped_sums += rewards
        original_sums += shaping.get_original_reward()
        for i in np.flatnonzero(dones):
            ends.append((infos[i]["episode"]["r"], shaped_sums[i], original_sums[i], infos[i]["episode"]["l"]))
            shaped_sums[i] = original_sums[i] = 0.0
    assert len(ends) >= 10
    for recorded, shaped, original, length in ends:
        assert recorded == pytest.approx(shaped, rel=1e-5, abs=1e-4) and original == length
    assert any(abs(recorded - length) > 1.0 for recorded, _, _, length in ends)


class EpisodeSums(gym.Wrapper):
    """Some other wrapper that writes ``info["episode"]`` from the rewards it is handed."""

    def reset(self, **kwargs):
        self.total = 0.0
        return self.env.reset(**kwargs)

    def step(self, action):
        observation, reward, terminated, truncated, info = self.env.step(action)
        self.total += float(reward)
        if terminated or truncated:
            info["episode"] = {"r": self.total, "l": 0, "t": 0.0}
        return observation, reward, terminated, truncated, info


def test_other_outer_episode_statistics_warn_once():
    env = EpisodeSums(PotentialShapingWrapper(gym.make("CartPole-v1"), cartpole_phi, 0.99))
    env.reset(seed=0)
    with pytest.warns(OuterEpisodeStatisticsWarning, match=r"PotentialShapingWrapper\(Monitor\(env") as caught:
        for _ in range(300):
            *_, terminated, truncated, info = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
    assert len([w for w in caught if issubclass(w.category, OuterEpisodeStatisticsWarning)]) == 1


def test_no_warning_without_outer_statistics(recwarn):
    env = PotentialShapingWrapper(chain(), linear_phi, 0.5)
    env.reset(seed=0)
    for _ in range(30):
        *_, terminated, truncated, _ = env.step(1)
        if terminated or truncated:
            env.reset()
    assert not [w for w in recwarn if issubclass(w.category, OuterEpisodeStatisticsWarning)]


def test_vec_wrapper_monitors_inside_and_dqn_logs_original_returns():
    venv = VecPotentialShaping(DummyVecEnv([lambda: gym.make("CartPole-v1")] * 2), cartpole_phi, gamma=0.99)
    assert is_vecenv_wrapped(venv, VecMonitor)
    model = _dqn(venv)
    model.learn(600)
    assert len(model.ep_info_buffer) >= 10
    assert all(ep["r"] == ep["l"] for ep in model.ep_info_buffer)
    monitored = VecPotentialShaping(DummyVecEnv([lambda: Monitor(gym.make("CartPole-v1"))]), cartpole_phi, 0.99)
    assert not is_vecenv_wrapped(monitored, VecMonitor)  # sub-env Monitors suffice


def test_wrapper_keeps_an_existing_monitor():
    inner = Monitor(gym.make("CartPole-v1"))
    env = PotentialShapingWrapper(inner, cartpole_phi, 0.99)
    assert env.env is inner and is_wrapped(env, Monitor)


# --- policy invariance and Theorem 1 on tabular MDPs --------------------------------------------------------
def random_mdp(rng, n_states=6, n_actions=3):
    """Transitions to ``n_states`` states plus one absorbing terminal state (index ``n_states``), random rewards."""
    p = rng.dirichlet(np.ones(n_states + 1), size=(n_states, n_actions))
    p = 0.8 * p + 0.2 * np.eye(n_states + 1)[n_states]  # every action terminates with probability >= 0.2
    rewards = rng.normal(size=(n_states, n_actions, n_states + 1))
    terminal = np.arange(n_states + 1) == n_states
    return p, rewards, terminal


def q_values(p, rewards, terminal, gamma):
    """Value iteration: ``Q(s, a) = E_s' [R(s, a, s') + gamma V(s')]``, ``V(terminal) = 0``."""
    values = np.zeros(p.shape[-1])
    for _ in range(10_000):
        q = (p * (rewards + gamma * np.where(terminal, 0.0, values))).sum(-1)
        new = np.append(q.max(axis=1), 0.0)
        if np.max(np.abs(new - values)) < 1e-13:
            return q
        values = new
    raise AssertionError("value iteration did not converge")


def shaped_mdp_rewards(rewards, phi, terminal, gamma):
    """``R'(s, a, s')`` from the package's :func:`shaped_reward` (phi over all states, terminal included)."""
    n_states, n_actions, _ = rewards.shape
    return shaped_reward(rewards, phi[:n_states, None, None], np.broadcast_to(phi, rewards.shape),
                         np.broadcast_to(terminal, rewards.shape), gamma)


@pytest.mark.parametrize("gamma", [0.9, 1.0])
def test_policy_invariance_on_random_mdps(gamma):
    rng = np.random.default_rng(0)
    for _ in range(25):
        p, rewards, terminal = random_mdp(rng)
        phi = np.append(rng.normal(size=p.shape[0]) * 5, 7.0)  # Phi(terminal) = 7 must be ignored
        q = q_values(p, rewards, terminal, gamma)
        q_shaped = q_values(p, shaped_mdp_rewards(rewards, phi, terminal, gamma), terminal, gamma)
        np.testing.assert_allclose(q_shaped, q - phi[:-1, None], atol=1e-9)  # Q'* = Q* - Phi
        np.testing.assert_array_equal(q_shaped.argmax(axis=1), q.argmax(axis=1))


def test_policy_invariance_needs_phi_zero_at_termination():
    """Negative control: keeping Phi(terminal) = 7 (no termination flag) changes optimal policies."""
    rng = np.random.default_rng(0)
    changed = 0
    for _ in range(25):
        p, rewards, terminal = random_mdp(rng)
        phi = np.append(rng.normal(size=p.shape[0]) * 5, 7.0)
        wrong = shaped_mdp_rewards(rewards, phi, np.zeros_like(terminal), 0.9)
        q = q_values(p, rewards, terminal, 0.9)
        changed += int(np.any(q_values(p, wrong, terminal, 0.9).argmax(axis=1) != q.argmax(axis=1)))
    assert changed > 0


@pytest.mark.parametrize("gamma", [0.9, 1.0])
def test_theorem_1_optimal_potential_removes_dependencies(gamma):
    rng = np.random.default_rng(1)
    for _ in range(25):
        p, rewards, terminal = random_mdp(rng)
        q = q_values(p, rewards, terminal, gamma)
        v_star = np.append(q.max(axis=1), 0.0)
        expected = (p * shaped_mdp_rewards(rewards, v_star, terminal, gamma)).sum(-1)  # R'(s, a) = E_s' R'(s, a, s')
        optimal = np.isclose(q, q.max(axis=1, keepdims=True), rtol=0, atol=1e-12)
        assert np.all(np.abs(expected[optimal]) < 1e-9)  # optimal actions: exactly 0 (up to rounding)
        assert np.all(expected[~optimal] < -1e-9)  # all others: negative
        np.testing.assert_allclose(expected, q - v_star[:-1, None], atol=1e-9)
