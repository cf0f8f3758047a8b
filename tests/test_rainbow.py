"""Tests for the Rainbow algorithm: C51 projection, prioritized n-step replay, noisy layers, training, save/load."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import KVWriter, Logger
from torch.nn import functional as F

from sb3_metashape.rainbow import CnnPolicy, MlpPolicy, PrioritizedReplayBuffer, Rainbow
from sb3_metashape.rainbow.buffers import SumTree
from sb3_metashape.rainbow.noisy import NoisyLinear, NoisyMLP
from sb3_metashape.rainbow.rainbow import categorical_projection

SMALL_NET = dict(net_arch=[16], head_arch=[16])


def small_rainbow(env="CartPole-v1", **kwargs) -> Rainbow:
    params = dict(learning_starts=32, batch_size=16, buffer_size=1_000, seed=0, policy_kwargs=SMALL_NET)
    params.update(kwargs)
    return Rainbow("MlpPolicy", env, **params)


def make_buffer(n_envs: int = 1, **kwargs) -> PrioritizedReplayBuffer:
    return PrioritizedReplayBuffer(
        100, spaces.Box(-np.inf, np.inf, (1,), np.float32), spaces.Discrete(2), device="cpu", n_envs=n_envs, **kwargs
    )


def add(buffer: PrioritizedReplayBuffer, obs, reward, done, truncated=None) -> None:
    """Add one step for all envs; observations are scalars, next observation is ``obs + 0.5``."""
    n_envs = buffer.n_envs
    obs = np.asarray(obs, dtype=np.float32).reshape(n_envs, 1)
    truncated = np.zeros(n_envs, dtype=bool) if truncated is None else np.asarray(truncated)
    infos = [{"TimeLimit.truncated": bool(t)} for t in truncated]
    buffer.add(obs, obs + 0.5, np.zeros(n_envs), np.asarray(reward, np.float32), np.asarray(done, np.float32), infos)


class RecordingWriter(KVWriter):
    def __init__(self):
        self.keys: set[str] = set()

    def write(self, key_values, key_excluded, step=0) -> None:
        self.keys.update(key_values)


# ---------------------------------------------------------------- C51 projection


def test_categorical_projection_matches_hand_computation():
    support = th.tensor([0.0, 1.0, 2.0])
    next_probs = th.tensor([[0.2, 0.3, 0.5]] * 4)
    rewards = th.tensor([[0.5], [1.5], [3.0], [-1.0]])
    dones = th.tensor([[0.0], [1.0], [0.0], [0.0]])
    discounts = th.tensor([[0.5], [0.5], [1.0], [1.0]])
    projected = categorical_projection(next_probs, rewards, dones, discounts, support)
    expected = th.tensor(
        [
            # Tz = 0.5 + 0.5 z = [0.5, 1, 1.5]: 0.2 split 0/1, 0.3 on 1, 0.5 split 1/2
            [0.1, 0.1 + 0.3 + 0.25, 0.25],
            # terminal: all mass at Tz = 1.5, split between atoms 1 and 2
            [0.0, 0.5, 0.5],
            # Tz = [3, 4, 5] clipped to v_max = 2
            [0.0, 0.0, 1.0],
            # Tz = [-1, 0, 1]: first two clipped to v_min = 0
            [0.5, 0.5, 0.0],
        ]
    )
    assert th.allclose(projected, expected, atol=1e-6)
    assert th.allclose(projected.sum(dim=1), th.ones(4))


# ---------------------------------------------------------------- sum tree and prioritized replay


def test_sum_tree_sums_and_prefix_search():
    tree = SumTree(5)
    tree.update(np.arange(5), np.array([1.0, 0.0, 2.0, 3.0, 4.0]))
    assert tree.total == 10.0
    assert tree.find(np.array([0.0, 0.999, 1.0, 2.999, 3.0, 5.999, 6.0, 9.999])).tolist() == [0, 0, 2, 2, 3, 3, 4, 4]
    tree.update(np.array([4]), 0.5)
    assert tree.total == 6.5
    assert tree[np.array([2, 4])].tolist() == [2.0, 0.5]


def test_per_sampling_probabilities_and_importance_weights():
    buffer = make_buffer(alpha=0.5, eps=0.0)
    for i in range(4):
        add(buffer, [i], [0.0], [0.0])
    # New transitions get the max priority (1 initially): uniform
    assert np.allclose(buffer.priorities[np.arange(4)], 1.0)

    errors = np.array([1.0, 4.0, 9.0, 16.0])
    buffer.update_priorities(np.arange(4), errors)
    expected_probs = np.sqrt(errors) / np.sqrt(errors).sum()  # p^alpha / sum, alpha = 0.5: [0.1, 0.2, 0.3, 0.4]
    assert buffer.max_priority == 16.0

    samples = buffer.sample(20_000, beta=0.4)
    frequencies = np.bincount(samples.indices, minlength=4) / 20_000
    assert np.allclose(frequencies, expected_probs, atol=2e-3)
    # Sampled observations are the stored ones
    assert np.array_equal(samples.observations.numpy().flatten(), samples.indices.astype(np.float32))

    # w_i = (N P(i))^-beta / max_j w_j: the rarest transition (P = 0.1) has weight 1
    expected_weights = (4 * expected_probs) ** -0.4 / (4 * 0.1) ** -0.4
    assert np.allclose(samples.weights.numpy().flatten(), expected_weights[samples.indices], atol=1e-6)
    assert np.allclose(buffer.sample(8, beta=0.0).weights.numpy(), 1.0)

    # A new transition gets the largest priority seen so far
    add(buffer, [4], [0.0], [0.0])
    assert buffer.priorities[np.array([4])][0] == pytest.approx(4.0)


def test_per_uniform_when_alpha_is_zero():
    buffer = make_buffer(alpha=0.0)
    for i in range(4):
        add(buffer, [i], [0.0], [0.0])
    buffer.update_priorities(np.arange(4), np.array([0.1, 1.0, 10.0, 100.0]))
    samples = buffer.sample(4_000, beta=1.0)
    assert np.allclose(np.bincount(samples.indices, minlength=4) / 4_000, 0.25, atol=2e-3)
    assert np.allclose(samples.weights.numpy(), 1.0)


def test_per_with_several_envs_maps_indices_to_env_slots():
    buffer = make_buffer(n_envs=3, alpha=1.0, eps=1e-12)
    for t in range(5):
        add(buffer, [10 * t + e for e in range(3)], [0.0] * 3, [0.0] * 3)
    assert buffer.n_transitions() == 15
    errors = np.zeros(15)
    errors[2 * 3 + 1] = 1.0  # time 2, env 1
    buffer.update_priorities(np.arange(15), errors)
    samples = buffer.sample(64)
    assert set(samples.indices.tolist()) == {7}
    assert np.allclose(samples.observations.numpy(), 21.0)
    # 3-step transition from time 2 of env 1: next observation after time 4 of env 1
    assert np.allclose(samples.next_observations.numpy(), 41.5)


# ---------------------------------------------------------------- n-step returns


def test_n_step_returns_termination_timeout_and_newest_transition():
    buffer = make_buffer(n_envs=2, n_steps=3, gamma=0.5)
    # env 0: rewards 1, 2, 3 (terminated), 4, 5   env 1: rewards 1, 2 (timeout), 3, 4, 5
    add(buffer, [0, 0], [1, 1], [0, 0])
    add(buffer, [1, 1], [2, 2], [0, 1], truncated=[False, True])
    add(buffer, [2, 2], [3, 3], [1, 0])
    add(buffer, [3, 3], [4, 4], [0, 0])
    add(buffer, [4, 4], [5, 5], [0, 0])
    time_inds = np.array([0, 1, 3, 4, 0, 1, 2])
    env_inds = np.array([0, 0, 0, 0, 1, 1, 1])
    obs, _, next_obs, dones, rewards, discounts = buffer._get_n_step_samples(time_inds, env_inds)
    expected = [
        # (return, discount, done, next obs)
        (1 + 0.5 * 2 + 0.25 * 3, 0.125, 1.0, 2.5),  # env 0, t=0: cut by the termination at t=2
        (2 + 0.5 * 3, 0.25, 1.0, 2.5),  # env 0, t=1
        (4 + 0.5 * 5, 0.25, 0.0, 4.5),  # env 0, t=3: stops at the newest transition, bootstraps
        (5, 0.5, 0.0, 4.5),  # env 0, t=4: the newest transition is 1-step
        (1 + 0.5 * 2, 0.25, 0.0, 1.5),  # env 1, t=0: cut by the timeout at t=1, bootstraps from its terminal obs
        (2, 0.5, 0.0, 1.5),  # env 1, t=1
        (3 + 0.5 * 4 + 0.25 * 5, 0.125, 0.0, 4.5),  # env 1, t=2: full 3-step return
    ]
    assert np.allclose(rewards.numpy().flatten(), [e[0] for e in expected])
    assert np.allclose(discounts.numpy().flatten(), [e[1] for e in expected])
    assert np.allclose(dones.numpy().flatten(), [e[2] for e in expected])
    assert np.allclose(next_obs.numpy().flatten(), [e[3] for e in expected])
    assert np.allclose(obs.numpy().flatten(), time_inds)
    # The temporary "newest is truncated" mark is reverted
    assert np.array_equal(buffer.timeouts[:5, 1], [0, 1, 0, 0, 0])


def test_n_step_timeout_is_termination_without_timeout_handling():
    buffer = make_buffer(n_steps=3, gamma=0.5, handle_timeout_termination=False)
    add(buffer, [0], [1], [0])
    add(buffer, [1], [2], [1], truncated=[True])
    add(buffer, [2], [3], [0])
    _, _, _, dones, rewards, discounts = buffer._get_n_step_samples(np.array([0]), np.array([0]))
    assert rewards.item() == pytest.approx(2.0) and discounts.item() == pytest.approx(0.25) and dones.item() == 1.0


# ---------------------------------------------------------------- noisy layers


def test_noisy_linear_factorised_noise():
    th.manual_seed(0)
    layer = NoisyLinear(3, 2, sigma_0=0.5)
    assert th.allclose(layer.weight_sigma, th.full((2, 3), 0.5 / np.sqrt(3)))
    x = th.randn(5, 3)
    noisy_weight = layer.weight_mu + layer.weight_sigma * th.outer(layer.eps_out, layer.eps_in)
    noisy_bias = layer.bias_mu + layer.bias_sigma * layer.eps_out
    assert th.allclose(layer(x), F.linear(x, noisy_weight, noisy_bias), atol=1e-6)
    assert th.allclose(layer(x, noise=False), F.linear(x, layer.weight_mu, layer.bias_mu))
    # Fixed noise between resets, new noise after
    assert th.equal(layer(x), layer(x))
    before = layer(x)
    layer.reset_noise()
    assert not th.allclose(layer(x), before)


def test_noisy_mlp_without_noise_is_plain():
    mlp = NoisyMLP(3, [4], 2, noisy=False)
    assert all(isinstance(layer, th.nn.Linear) for layer in mlp.layers)
    assert sum(p.numel() for p in mlp.parameters()) == 3 * 4 + 4 + 4 * 2 + 2


def test_noise_resampled_every_training_step_and_rollout():
    model = small_rainbow()
    model.learn(64)
    online = model.q_net.value_head.layers[0]
    target = model.q_net_target.value_head.layers[0]
    online_eps, target_eps = online.eps_in.clone(), target.eps_in.clone()
    model.train(gradient_steps=1, batch_size=8)
    assert not th.allclose(online.eps_in, online_eps)
    assert not th.allclose(target.eps_in, target_eps)
    assert not th.allclose(online.eps_in, target.eps_in)

    online_eps = online.eps_in.clone()
    model.learning_starts = 10**6  # collection only, no gradient step
    model.learn(1, reset_num_timesteps=False)
    assert not th.allclose(online.eps_in, online_eps)


def test_deterministic_prediction_ignores_noise():
    model = small_rainbow()
    obs = np.random.default_rng(0).normal(size=(64, 4)).astype(np.float32)
    deterministic = model.predict(obs, deterministic=True)[0]
    q_mean = model.q_net.q_values(th.as_tensor(obs), noise=False)
    assert np.array_equal(deterministic, q_mean.argmax(dim=1).numpy())
    model.policy.reset_noise()
    assert np.array_equal(model.predict(obs, deterministic=True)[0], deterministic)
    noisy = model.predict(obs, deterministic=False)[0]
    assert np.array_equal(noisy, model.q_net.q_values(th.as_tensor(obs)).argmax(dim=1).numpy())


# ---------------------------------------------------------------- network, value, potential


def test_distribution_q_values_and_potential():
    model = small_rainbow(n_atoms=11, v_min=-5.0, v_max=5.0)
    obs = th.as_tensor(np.random.default_rng(1).normal(size=(7, 4)).astype(np.float32))
    log_probs = model.q_net(obs)
    assert log_probs.shape == (7, 2, 11)
    assert th.allclose(log_probs.exp().sum(dim=2), th.ones(7, 2), atol=1e-6)
    assert th.allclose(model.q_net.support, th.linspace(-5, 5, 11))

    q_mean = (model.q_net(obs, noise=False).exp() * th.linspace(-5, 5, 11)).sum(dim=2)
    assert th.allclose(model.policy.value(obs), q_mean.max(dim=1).values, atol=1e-6)
    potential = model.potential(obs.numpy())
    assert potential.shape == (7,) and potential.dtype == np.float32
    assert np.allclose(potential, q_mean.max(dim=1).values.detach().numpy(), atol=1e-6)
    assert model.potential(obs.numpy()[0]).shape == (1,)


def test_dueling_combination():
    model = small_rainbow(n_atoms=5)
    net = model.q_net
    obs = th.randn(3, 4)
    latent = net.trunk(obs)
    value = net.value_head(latent).view(-1, 1, 5)
    advantage = net.advantage_head(latent).view(-1, 2, 5)
    expected = th.log_softmax(value + advantage - advantage.mean(dim=1, keepdim=True), dim=2)
    assert th.allclose(net(obs), expected, atol=1e-6)


# ---------------------------------------------------------------- training step


def test_train_step_loss_is_weighted_kl_with_double_q_target():
    model = small_rainbow(learning_rate=0.0, n_atoms=11, v_min=-10.0, v_max=10.0)
    model.learn(64)
    # Make the target network prefer action 1 (mass moved to its high atoms), unlike the online network
    with th.no_grad():
        model.q_net_target.advantage_head.layers[-1].bias_mu[11:22] += 5.0 * th.linspace(-1, 1, 11)
    buffer = model.replay_buffer
    tree_nodes, max_priority = buffer.priorities.nodes.copy(), buffer.max_priority
    writer = RecordingWriter()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    model._current_progress_remaining = 0.5
    np.random.seed(3)
    model.train(gradient_steps=1, batch_size=16)
    loss = model.logger.name_to_value["train/loss"]
    assert model.logger.name_to_value["train/per_beta"] == pytest.approx(0.7)
    priorities_after = buffer.priorities.nodes.copy()

    # Replay the same minibatch (same priorities and RNG state); lr = 0 keeps the weights, noise is the one used
    buffer.priorities.nodes[:], buffer.max_priority = tree_nodes, max_priority
    np.random.seed(3)
    data = buffer.sample(16, beta=0.7)
    batch = th.arange(16)
    support = th.linspace(-10, 10, 11)

    def weighted_kl(next_actions: th.Tensor) -> tuple[float, th.Tensor]:
        with th.no_grad():
            next_probs = model.q_net_target(data.next_observations)[batch, next_actions].exp()
            target = categorical_projection(next_probs, data.rewards, data.dones, data.discounts, support)
            log_probs = model.q_net(data.observations)[batch, data.actions.long().flatten()]
            kl = (th.special.xlogy(target, target) - target * log_probs).sum(dim=1)
        return (data.weights.flatten() * kl).mean().item(), kl

    online_argmax = model.q_net.q_values(data.next_observations).argmax(dim=1)
    target_argmax = model.q_net_target.q_values(data.next_observations).argmax(dim=1)
    assert (online_argmax != target_argmax).any()
    double_loss, kl = weighted_kl(online_argmax)
    target_argmax_loss, _ = weighted_kl(target_argmax)
    assert loss == pytest.approx(double_loss, rel=1e-5)
    assert loss != pytest.approx(target_argmax_loss, rel=1e-3)
    # Priorities were set to (KL + eps)^alpha
    leaves = buffer.priorities.n_leaves + data.indices
    assert np.allclose(priorities_after[leaves], (kl.numpy() + model.per_eps) ** model.per_alpha, rtol=1e-5)


def test_beta_anneals_to_one_and_exploration_defaults():
    model = small_rainbow()
    assert model.beta_schedule(1.0) == pytest.approx(0.4)
    assert model.beta_schedule(0.5) == pytest.approx(0.7)
    assert model.beta_schedule(0.0) == pytest.approx(1.0)
    assert model.exploration_initial_eps == 0.0 and model.exploration_final_eps == 0.0

    plain = small_rainbow(policy_kwargs=dict(noisy=False, **SMALL_NET))
    assert plain.exploration_initial_eps == 1.0 and plain.exploration_final_eps == 0.01
    assert not any("sigma" in name for name, _ in plain.policy.named_parameters())


def test_multi_env_learning_and_logger_keys():
    env = make_vec_env("CartPole-v1", n_envs=4, seed=0)
    model = small_rainbow(env, train_freq=2, target_update_interval=40)
    writer = RecordingWriter()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    model.learn(400, log_interval=1)
    assert isinstance(model.replay_buffer, PrioritizedReplayBuffer)
    assert model.replay_buffer.n_envs == 4 and model.replay_buffer.n_transitions() == 400
    assert model._n_updates > 0
    assert {"train/loss", "train/n_updates", "rollout/ep_rew_mean", "rollout/exploration_rate"} <= writer.keys
    # Every env slot got priorities, not only env 0
    assert np.all(model.replay_buffer.priorities[np.arange(400)] > 0)


def test_discrete_observations():
    model = small_rainbow("FrozenLake-v1", learning_starts=16, train_freq=4)
    model.learn(80)
    assert model.potential(np.array([0, 5, 15])).shape == (3,)


def test_requires_prioritized_buffer_and_discrete_actions():
    from stable_baselines3.common.buffers import ReplayBuffer

    with pytest.raises(AssertionError, match="PrioritizedReplayBuffer"):
        small_rainbow(replay_buffer_class=ReplayBuffer)
    with pytest.raises(AssertionError):
        small_rainbow("Pendulum-v1")


def test_n_steps_and_per_parameters_reach_the_buffer():
    policy_kwargs = dict(SMALL_NET)
    replay_buffer_kwargs = dict(handle_timeout_termination=False)
    model = small_rainbow(
        n_steps=5, gamma=0.9, per_alpha=0.7, per_eps=1e-3,
        policy_kwargs=policy_kwargs, replay_buffer_kwargs=replay_buffer_kwargs,
    )
    buffer = model.replay_buffer
    assert (buffer.n_steps, buffer.gamma, buffer.alpha, buffer.eps) == (5, 0.9, 0.7, 1e-3)
    assert not buffer.handle_timeout_termination
    # The caller's dicts are not modified
    assert policy_kwargs == SMALL_NET and replay_buffer_kwargs == dict(handle_timeout_termination=False)


def test_cnn_policy_builds():
    env = gym.make("CartPole-v1")
    image_space = spaces.Box(0, 255, (1, 36, 36), np.uint8)
    policy = CnnPolicy(image_space, env.action_space, lambda _: 1e-3, n_atoms=11)
    assert policy.net_args["net_arch"] == [] and policy.net_args["head_arch"] == [512]
    obs = th.as_tensor(image_space.sample()[None]).float()
    assert policy.q_net(obs).shape == (1, 2, 11)
    assert policy.value(obs).shape == (1,)
    assert Rainbow.policy_aliases == {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}


# ---------------------------------------------------------------- save / load


def test_save_load_round_trip(tmp_path):
    model = small_rainbow(n_atoms=21, v_min=-20.0, v_max=20.0)
    model.learn(128)
    obs = np.random.default_rng(2).normal(size=(32, 4)).astype(np.float32)
    actions = model.predict(obs, deterministic=True)[0]
    noisy_actions = model.predict(obs, deterministic=False)[0]
    potential = model.potential(obs)

    model.save(tmp_path / "rainbow.zip")
    loaded = Rainbow.load(tmp_path / "rainbow.zip", env=model.get_env())
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], actions)
    # The current noise sample is part of the saved state
    assert np.array_equal(loaded.predict(obs, deterministic=False)[0], noisy_actions)
    assert np.allclose(loaded.potential(obs), potential)
    assert (loaded.q_net.n_atoms, loaded.q_net.v_min, loaded.q_net.v_max) == (21, -20.0, 20.0)
    assert loaded.replay_buffer.n_steps == 3
    # Parameters given at load time reach the new buffer
    assert Rainbow.load(tmp_path / "rainbow.zip", env=model.get_env(), n_steps=2).replay_buffer.n_steps == 2
    assert loaded.per_beta_initial == model.per_beta_initial
    # Training continues after loading
    loaded.learn(64, reset_num_timesteps=False)
    assert loaded._n_updates > 0


def test_hard_target_update_every_interval():
    model = small_rainbow(target_update_interval=10, learning_starts=10_000, train_freq=1)
    model.learn(9)
    with th.no_grad():
        for param in model.q_net.parameters():
            param.add_(1.0)
    assert not any(th.equal(p, q) for p, q in zip(model.q_net.parameters(), model.q_net_target.parameters()))
    model.learn(1, reset_num_timesteps=False)  # 10th env step: hard copy (tau = 1)
    assert all(th.equal(p, q) for p, q in zip(model.q_net.parameters(), model.q_net_target.parameters()))


def test_same_seed_same_weights():
    # Sequentially: the seed is applied to the global RNGs at construction
    first = small_rainbow().learn(150)
    second = small_rainbow().learn(150)
    assert first._n_updates > 0
    assert all(th.equal(p, q) for p, q in zip(first.policy.parameters(), second.policy.parameters()))
