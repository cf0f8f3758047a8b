"""LIRPG-META: intrinsic returns against a loop, the meta-gradient reaching only the reward, and meta-testing
that learns from the learned reward instead of the task's."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN

from sb3_metashape.experiments.evaluation import make_agent
from sb3_metashape.experiments.domains import get_domain
from sb3_metashape.experiments.methods import METHODS
from sb3_metashape.lirpg import IntrinsicRewardWrapper, LIRPGMeta, discounted_returns
from sb3_metashape.tasks import CartPoles


def test_discounted_returns_restart_at_each_episode_and_stop_at_the_rollout_end():
    rewards = th.tensor([1.0, 2.0, 3.0, 4.0, 5.0], dtype=th.float64)
    starts = th.tensor([1.0, 0.0, 1.0, 0.0, 0.0], dtype=th.float64)
    gamma = 0.9
    expected, future = [], 0.0
    for t in reversed(range(5)):
        future = rewards[t].item() + (0.0 if t + 1 == 5 or starts[t + 1] else gamma * future)
        expected.append(future)
    np.testing.assert_allclose(discounted_returns(rewards, starts, gamma).numpy(), expected[::-1])


def test_meta_training_moves_the_reward_only_and_counts_like_the_others(tmp_path):
    train, _ = CartPoles(max_episode_steps=50).split(6, 1, seed=0)
    model = LIRPGMeta("MlpPolicy", train, meta_batch_size=3, steps_per_task=20, gradient_steps=2, seed=0,
                      device="cpu")
    assert set(model._meta_parameters()) == {"reward." + n for n, _ in model.reward_net.named_parameters()}
    before = th.nn.utils.parameters_to_vector(model.reward_net.parameters()).clone()
    model.learn(300)
    assert (model.num_timesteps, model._n_updates) == (300, 10)
    assert not th.allclose(before, th.nn.utils.parameters_to_vector(model.reward_net.parameters()))
    model.save(tmp_path / "lirpg.zip")
    loaded = LIRPGMeta.load(tmp_path / "lirpg.zip", device="cpu")
    for a, b in zip(model.reward_net.parameters(), loaded.reward_net.parameters()):
        assert th.equal(a, b)
    with pytest.raises(ValueError, match="first_order"):
        LIRPGMeta("MlpPolicy", train, first_order=True)


def test_the_stock_agent_learns_from_the_learned_reward_and_not_the_tasks(tmp_path):
    train, test = CartPoles(max_episode_steps=50).split(6, 1, seed=0)
    meta = LIRPGMeta("MlpPolicy", train, meta_batch_size=3, steps_per_task=20, seed=0, device="cpu")
    reward = meta.intrinsic_reward()
    env = IntrinsicRewardWrapper(test[0].make_env(), reward)
    agent = DQN("MlpPolicy", env, learning_starts=10, buffer_size=200, seed=0, device="cpu").learn(60)
    buffer = agent.replay_buffer
    n = buffer.size()
    recomputed = [reward(buffer.observations[i, 0], buffer.actions[i, 0, 0], buffer.next_observations[i, 0])
                  for i in range(n)]
    np.testing.assert_allclose(buffer.rewards[:n, 0], recomputed, rtol=1e-5)  # CartPole's own reward is 1
    assert np.ptp(buffer.rewards[:n, 0]) > 0
    _, _, _, _, info = env.step(0)
    assert info["extrinsic_reward"] == 1.0


def test_the_runner_wraps_the_stock_agent_of_lirpg_meta(tmp_path):
    domain = get_domain("cartpoles")
    config = {"meta": dict(total_timesteps=120, meta_batch_size=3, steps_per_task=20, gradient_steps=1),
              "test": dict(agent=dict(learning_starts=10, train_freq=4, gradient_steps=1, batch_size=8,
                                      buffer_size=200, target_update_interval=50),
                           total_gradient_steps=4, eval_interval=2, n_eval_episodes=1)}
    ctx = domain.context(config, 0)
    train, test = ctx.distribution.split(6, 1, seed=0)
    METHODS["lirpg_meta"].meta_train(ctx, train, tmp_path)
    agent = make_agent(METHODS["lirpg_meta"], ctx, "shaping", test[0].index, tmp_path)
    assert any(isinstance(w, IntrinsicRewardWrapper) for w in _wrappers(agent.env.envs[0]))
    plain = make_agent(METHODS["no_shaping"], ctx, "shaping", test[0].index, None)
    assert not any(isinstance(w, IntrinsicRewardWrapper) for w in _wrappers(plain.env.envs[0]))


def _wrappers(env: gym.Env) -> list[gym.Env]:
    chain = [env]
    while hasattr(chain[-1], "env"):
        chain.append(chain[-1].env)
    return chain


def test_the_intrinsic_reward_reads_maze_frames_as_the_network_does(tmp_path):
    from sb3_metashape.tasks import GridMazes

    train, test = GridMazes(size=5, max_episode_steps=25).split(6, 1, seed=0)
    LIRPGMeta("CnnPolicy", train, meta_batch_size=3, steps_per_task=20, seed=0, device="cpu").save(tmp_path / "m.zip")
    meta = LIRPGMeta.load(tmp_path / "m.zip", device="cpu")
    reward = meta.intrinsic_reward()
    assert reward.transpose_images  # the env gives HWC frames, the network reads CHW
    env = test[0].make_env()
    obs, _ = env.reset(seed=0)
    next_obs, *_ = env.step(1)
    chw = [th.as_tensor(o).permute(2, 0, 1)[None] for o in (obs, next_obs)]
    with th.no_grad():
        expected = meta.reward_net(chw[0], th.tensor([1]), chw[1]).item()
    assert reward(obs, 1, next_obs) == pytest.approx(expected)
