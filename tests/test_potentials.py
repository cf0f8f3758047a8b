"""The section 5.2 baselines (RandomNoisePotential, RandomNetworkPotential) and the references (OraclePotential,
ScaledPotential)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_checker import check_env
from torch import nn

from sb3_metashape.shaping.potentials import (
    OraclePotential,
    RandomNetworkPotential,
    RandomNoisePotential,
    ScaledPotential,
)
from sb3_metashape.shaping.prior import Prior
from sb3_metashape.shaping.wrappers import PotentialShapingWrapper
from sb3_metashape.tasks import GridMazes

CARTPOLE = gym.make("CartPole-v1").observation_space
OBS = np.random.default_rng(0).normal(size=(64, 4)).astype(np.float32)


def test_random_noise_is_seeded_and_scaled():
    a, b, c = RandomNoisePotential(2.0, seed=1), RandomNoisePotential(2.0, seed=1), RandomNoisePotential(2.0, seed=2)
    first = a(OBS)
    assert first.shape == (64,) and first.dtype == np.float64
    np.testing.assert_array_equal(first, b(OBS))
    np.testing.assert_array_equal(a(OBS), b(OBS))  # the same stream, call after call
    assert not np.allclose(first, c(OBS))
    assert not np.allclose(first, a(OBS))  # fresh noise each time, not a function of the state
    draws = RandomNoisePotential(2.0, seed=0)(np.zeros((20_000, 1)))
    assert abs(draws.mean()) < 0.05 and abs(draws.std() - 2.0) < 0.05
    np.testing.assert_array_equal(RandomNoisePotential(0.0, seed=0)(OBS), np.zeros(64))


@pytest.mark.parametrize("scale", [-1.0, float("nan")])
def test_random_noise_rejects_bad_scales(scale):
    with pytest.raises(ValueError, match="scale must be >= 0"):
        RandomNoisePotential(scale)


def test_random_noise_in_the_wrapper_needs_gamma_and_is_reproducible():
    with pytest.raises(ValueError, match="gamma is required"):
        PotentialShapingWrapper(gym.make("CartPole-v1"), RandomNoisePotential(seed=0))

    def rewards(seed):
        env = PotentialShapingWrapper(gym.make("CartPole-v1"), RandomNoisePotential(1.0, seed=seed), gamma=0.99)
        env.reset(seed=0)
        return [env.step(0)[1] for _ in range(5)]

    assert rewards(3) == rewards(3) and rewards(3) != rewards(4)
    assert all(r != 1.0 for r in rewards(3))


def test_random_network_is_seeded_and_leaves_torch_rng_alone():
    th.manual_seed(123)
    expected_next = th.rand(3)
    th.manual_seed(123)
    a = RandomNetworkPotential(CARTPOLE, seed=5)
    np.testing.assert_array_equal(th.rand(3), expected_next)  # the global generator was not advanced
    b, c = RandomNetworkPotential(CARTPOLE, seed=5), RandomNetworkPotential(CARTPOLE, seed=6)
    assert isinstance(a, Prior)
    np.testing.assert_array_equal(a(OBS), b(OBS))
    assert not np.allclose(a(OBS), c(OBS))
    assert a.metadata["algorithm"] == "RandomNetworkPotential" and a.metadata["seed"] == 5


def test_random_network_without_seed_records_the_seed_it_drew():
    a, b = RandomNetworkPotential(CARTPOLE), RandomNetworkPotential(CARTPOLE)
    assert a.metadata["seed"] != b.metadata["seed"]
    assert not np.allclose(a(OBS), b(OBS))
    np.testing.assert_array_equal(RandomNetworkPotential(CARTPOLE, seed=a.metadata["seed"])(OBS), a(OBS))


def test_random_network_is_the_md3qn_v_head():
    prior = RandomNetworkPotential(CARTPOLE, seed=0, gamma=0.9)
    linears = [m for m in prior.value_head.modules() if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(4, 32), (32, 32), (32, 1)]  # MD3QNPolicy's MLP
    assert prior.gamma == 0.9
    custom = RandomNetworkPotential(CARTPOLE, seed=0, net_arch=[8])
    assert [m.out_features for m in custom.value_head.modules() if isinstance(m, nn.Linear)] == [8, 1]


def test_random_network_on_images_feeds_the_cnn_channel_first():
    image = spaces.Box(0, 255, (64, 64, 3), np.uint8)
    prior = RandomNetworkPotential(image, seed=0)
    assert prior.transpose_images and prior.network_observation_space.shape == (3, 64, 64)
    first = RandomNetworkPotential(spaces.Box(0, 255, (3, 64, 64), np.uint8), seed=0)
    assert not first.transpose_images
    frames = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    np.testing.assert_allclose(prior(frames), first(frames.transpose(0, 3, 1, 2)), rtol=1e-5, atol=1e-7)


def test_random_network_in_the_wrapper():
    prior = RandomNetworkPotential(CARTPOLE, seed=0, gamma=0.9)
    env = PotentialShapingWrapper(gym.make("CartPole-v1"), prior)
    check_env(env)
    obs, _ = env.reset(seed=0)
    next_obs, reward, terminated, _, info = env.step(1)
    phi = [prior.value(o) for o in (obs, next_obs)]  # what the wrapper asks; a batch agrees only to float32 rounding
    assert not terminated and reward == info["original_reward"] + 0.9 * phi[1] - phi[0]


def test_oracle_potential_is_v_star_at_the_agent_cell():
    task = GridMazes().task(3)
    values = GridMazes.optimal_values(task)
    cells, observations = GridMazes.free_cell_observations(task)
    np.testing.assert_allclose(OraclePotential(task)(observations), values[cells[:, 0], cells[:, 1]])


def test_oracle_shaping_is_gamma_v_star_next_minus_v_star_with_the_mazes_gamma():
    """The wrapper takes the oracle's own gamma, the one V* discounts with; V* of the goal (terminal) counts as 0."""
    task = GridMazes(gamma=0.9).task(3)
    values = GridMazes.optimal_values(task)

    def v_star(observation: np.ndarray) -> float:
        return float(values.reshape(-1)[observation[..., 2].reshape(-1).argmax()])

    env = PotentialShapingWrapper(task.make_env(), OraclePotential(task))
    observation, _ = env.reset(seed=0)
    rng, terminated, steps = np.random.default_rng(0), False, 0
    while not terminated and steps < 200:
        next_observation, shaped, terminated, truncated, info = env.step(int(rng.integers(4)))
        expected = info["original_reward"] + 0.9 * (0.0 if terminated else v_star(next_observation)) - v_star(observation)
        assert shaped == pytest.approx(expected, abs=1e-12)
        observation, steps = (env.reset()[0] if truncated else next_observation), steps + 1
    assert steps > 1


def test_scaled_potential_is_c_times_the_potential_and_keeps_its_gamma():
    prior = RandomNetworkPotential(CARTPOLE, seed=0, gamma=0.95)
    half = ScaledPotential(prior, 0.5)
    np.testing.assert_allclose(half(OBS), 0.5 * prior(OBS))
    assert half.gamma == 0.95 and ScaledPotential(np.sum, 2.0).gamma is None  # a plain callable has none
    env = PotentialShapingWrapper(gym.make("CartPole-v1"), half)  # the prior's gamma, through the scaled potential
    assert env.gamma == 0.95
    for scale in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="finite"):
            ScaledPotential(prior, scale)
