"""PEARL's posterior and MQL's propensity weights against closed forms; PEARL with MD3QN telling two bandits with
opposite best arms apart by their inferred context, in meta-training and meta-testing."""

import numpy as np
import pytest
import torch as th

from sb3_metashape.context import (
    ContextEncoder,
    PropensityClassifier,
    effective_sample_size,
    kl_to_standard_normal,
    product_of_gaussians,
)

from bandits import TwoArmedBandits


def test_the_product_of_gaussian_factors_is_the_normalised_product_of_their_densities():
    generator = th.Generator().manual_seed(0)
    means = th.randn(4, 3, generator=generator, dtype=th.float64)
    variances = th.rand(4, 3, generator=generator, dtype=th.float64) + 0.1
    mean, variance = product_of_gaussians(means, variances)
    # closed form, by completing the square in the sum of the factors' log densities, on a grid per latent dim
    grid = th.linspace(-6, 6, 200001, dtype=th.float64)
    for d in range(3):
        log_density = (-(grid[:, None] - means[:, d]).square() / (2 * variances[:, d])).sum(-1)
        density = th.exp(log_density - log_density.max())
        density /= th.trapezoid(density, grid)
        grid_mean = th.trapezoid(grid * density, grid)
        grid_variance = th.trapezoid((grid - grid_mean).square() * density, grid)
        assert mean[d].item() == pytest.approx(grid_mean.item(), abs=1e-6)
        assert variance[d].item() == pytest.approx(grid_variance.item(), rel=1e-5)


def test_one_factor_is_its_own_product_and_the_kl_is_zero_at_the_prior():
    means, variances = th.tensor([[0.3, -1.0]]), th.tensor([[0.5, 2.0]])
    mean, variance = product_of_gaussians(means, variances)
    th.testing.assert_close(mean, means[0])
    th.testing.assert_close(variance, variances[0])
    assert kl_to_standard_normal(th.zeros(2), th.ones(2)).item() == pytest.approx(0.0)
    expected = th.distributions.kl_divergence(th.distributions.Normal(means[0], variances[0].sqrt()),
                                              th.distributions.Normal(0.0, 1.0)).sum()
    assert kl_to_standard_normal(mean, variance).item() == pytest.approx(expected.item(), rel=1e-6)


def test_the_encoder_posterior_narrows_with_more_context():
    th.manual_seed(0)
    encoder = ContextEncoder(transition_dim=5, latent_dim=2)
    context = th.randn(3, 8, 5)  # 3 tasks, 8 transitions each
    mean, variance = encoder(context)
    assert mean.shape == variance.shape == (3, 2)
    _, fewer = encoder(context[:, :4])
    assert (variance < fewer).all()  # every factor adds precision


def test_propensity_weights_match_the_true_density_ratio():
    generator = th.Generator().manual_seed(0)
    train = th.randn(4000, 1, generator=generator, dtype=th.float64)  # meta-training data: N(0, 1)
    new = th.randn(1000, 1, generator=generator, dtype=th.float64) + 1.0  # the new task's: N(1, 1)
    classifier = PropensityClassifier(1).double().fit(train, new)
    x = th.linspace(-1.5, 2.5, 9, dtype=th.float64)[:, None]
    true_ratio = th.exp(x[:, 0] - 0.5)  # N(1, 1) / N(0, 1)
    np.testing.assert_allclose(classifier.density_ratio(x).numpy(), true_ratio.numpy(), rtol=0.1)  # measured: 0.04
    weights = classifier.density_ratio(train)
    assert 0.0 < effective_sample_size(weights).item() < 1.0
    assert effective_sample_size(th.ones(10)).item() == pytest.approx(1.0)


# --- PEARL with MD3QN ---------------------------------------------------------------------------------------------
def _pearl_on_bandits(seed: int = 0, total: int = 800):
    """PEARL on the two bandits; the TD loss of a 0/1 reward is small, so the KL weight is too (PEARL's 0.1 keeps
    every posterior at the prior here)."""
    from sb3_metashape.context import PEARLDQN

    return PEARLDQN("MlpPolicy", TwoArmedBandits(), meta_batch_size=2, steps_per_task=20, gradient_steps=50,
                    batch_size=16, context_size=16, kl_weight=0.001, n_steps=1, learning_rate=3e-3,
                    exploration_fraction=0.3, target_update_interval=100, seed=seed, device="cpu").learn(total)


def _greedy_arm(model, z: th.Tensor) -> int:
    with th.no_grad():
        return int(model.q_net(th.ones(1, 1), z.view(1, -1)).argmax())


@pytest.mark.parametrize("seed", [0, 1])
def test_the_inferred_context_picks_each_tasks_arm_where_one_network_without_it_cannot(seed):
    """Both bandits show the same observation and want opposite arms: only z can tell them apart, so a network that
    drops the context gets at most one of the two right."""
    model = _pearl_on_bandits(seed)
    means = {}
    for good in (0, 1):  # the meta-training task with this good arm that has the most data
        key = max((k for k in model.replay_buffer.slots if int(k.rsplit("/", 1)[1]) % 2 == good),
                  key=model.replay_buffer.size)
        with th.no_grad():
            mean, _ = model.policy.posterior(model.replay_buffer.sample([key], 16), 1)
        means[good] = mean
        assert _greedy_arm(model, mean) == good
    assert (means[0] - means[1]).norm() > 0.5  # the posteriors of the two tasks are apart
    zero = th.zeros(1, model.policy.latent_dim)
    assert {_greedy_arm(model, zero)} <= {0, 1}  # one action for both tasks: the same observation, the same z


def test_meta_testing_infers_the_new_tasks_context_from_its_own_transitions_without_an_update(tmp_path):
    from sb3_metashape.meta_test import PEARLMetaTestDQN

    model = _pearl_on_bandits(0)
    model.save(tmp_path / "pearl.zip")
    for index in (0, 1):
        env = TwoArmedBandits().task(index).make_env()
        agent = PEARLMetaTestDQN.from_meta(tmp_path / "pearl.zip", env, learning_starts=1000, seed=0, device="cpu")
        assert (agent.kl_weight, agent.context_size, agent.n_steps) == (0.001, 16, 1)  # the meta model's
        agent.learn(40)  # random pulls only: no gradient step
        assert agent._n_updates == 0
        th.manual_seed(index)
        agent.infer_task_variable()
        assert int(agent.predict(np.ones(1, np.float32), deterministic=True)[0]) == index % 2


def test_pearl_loss_is_td_plus_weighted_kl_and_the_td_term_trains_the_encoder():
    from sb3_metashape.context import pearl_loss

    model = _pearl_on_bandits(0, total=200)
    keys = [task.task_id for task in model._meta_batch]
    context, batch = model.replay_buffer.sample(keys, 8), model.replay_buffer.sample(keys, 8)
    th.manual_seed(3)
    loss, td, kl = pearl_loss(model.policy, context, batch, 2, kl_weight=0.25)
    assert loss.item() == pytest.approx(td.item() + 0.25 * kl.item(), rel=1e-6)
    model.policy.zero_grad()
    pearl_loss(model.policy, context, batch, 2, kl_weight=0.0)[0].backward()
    encoder_grad = sum(p.grad.abs().sum() for p in model.policy.encoder.parameters() if p.grad is not None)
    assert encoder_grad > 0
    assert all(p.grad is None or not p.grad.any() for p in model.policy.q_net_target.parameters())


def test_pearls_prior_is_the_value_at_the_prior_mean_of_z_and_the_model_reloads(tmp_path):
    from sb3_metashape.context import PEARLDQN

    model = _pearl_on_bandits(0, total=200)
    obs = np.array([[1.0], [0.0], [0.5]], np.float32)
    with th.no_grad():
        expected = model.q_net.value(th.as_tensor(obs), th.zeros(1, model.policy.latent_dim)).numpy()
    np.testing.assert_allclose(model.prior()(obs), expected, rtol=1e-6)
    model.save(tmp_path / "pearl.zip")
    loaded = PEARLDQN.load(tmp_path / "pearl.zip", device="cpu")
    z = th.randn(3, model.policy.latent_dim)
    with th.no_grad():
        th.testing.assert_close(loaded.q_net(th.as_tensor(obs), z), model.q_net(th.as_tensor(obs), z))
        assert sum(p.numel() for p in loaded.policy.encoder.parameters()) > 0
    with pytest.raises(RuntimeError, match="task variable"):
        loaded.q_net(th.as_tensor(obs))  # a loaded network acts only once z is inferred


def test_agents_refuse_a_meta_model_of_the_other_kind(tmp_path):
    from sb3_metashape import NaiveAveragingDQN
    from sb3_metashape.meta_test import AdaptiveShapingDQN, PEARLMetaTestDQN

    _pearl_on_bandits(0, total=100).save(tmp_path / "pearl.zip")
    NaiveAveragingDQN("MlpPolicy", TwoArmedBandits(), meta_batch_size=2, steps_per_task=20, gradient_steps=1,
                      seed=0, device="cpu").learn(40).save(tmp_path / "naive.zip")
    env = TwoArmedBandits().task(0).make_env()
    with pytest.raises(ValueError, match="takes a task variable"):
        AdaptiveShapingDQN.from_meta(tmp_path / "pearl.zip", env)
    with pytest.raises(ValueError, match="takes no task variable"):
        PEARLMetaTestDQN.from_meta(tmp_path / "naive.zip", env)


def _assert_algorithm_2_reads_the_inferred_z(inferred):
    """Each agent's eq. 10 reads V(s, z) and A(s, z, .) of both networks at its inferred z (its loss equals eq. 10
    computed at an explicit z), another task's z changes eq. 10's loss, and Algorithm 2's updates run on the context
    network."""
    from sb3_metashape.meta_dqn.maml import double_dqn_targets, td_loss
    from sb3_metashape.meta_test.adaptive_dqn import shaped_n_step_reward

    for index, (agent, z) in inferred.items():
        samples = agent._sample_batch(8)
        with th.no_grad():
            value, advantage = agent.q_net.value_and_advantage(samples.observations, z)
            next_value, next_advantage = agent.q_net.value_and_advantage(samples.next_observations, z)
            _, next_advantage_target = agent.q_net_target.value_and_advantage(samples.next_observations, z)
            shaped = shaped_n_step_reward(samples.rewards, value, next_value, samples.dones, samples.discounts)
            target = double_dqn_targets(next_advantage, next_advantage_target, shaped, samples.dones,
                                        samples.discounts)
            loss = agent.advantage_loss(samples).item()
            assert loss == pytest.approx(td_loss(advantage, samples.actions, target).item(), rel=1e-6)
            agent.policy.set_task_variable(inferred[1 - index][1])  # the other task's z
            assert agent.advantage_loss(samples).item() != pytest.approx(loss, rel=1e-3)
        agent.policy.set_task_variable(z)
        agent.learn(20, reset_num_timesteps=False)  # Algorithm 2's updates run on the context network
        assert agent._n_updates > 0


def test_ours_pearl_runs_algorithm_2_on_the_inferred_context(tmp_path):
    """OURS + PEARL: Algorithm 2's A head and shaping potential are read at the z inferred from the new task; with
    another task's z the arm and the eq. 10 loss change."""
    from sb3_metashape.meta_test import PEARLAdaptiveShapingDQN

    _pearl_on_bandits(0).save(tmp_path / "pearl.zip")
    inferred = {}
    for index in (0, 1):
        env = TwoArmedBandits().task(index).make_env()
        agent = PEARLAdaptiveShapingDQN.from_meta(tmp_path / "pearl.zip", env, learning_starts=40, train_freq=1,
                                                  batch_size=8, seed=0, device="cpu")
        agent.learn(40)  # random pulls only
        th.manual_seed(index)
        inferred[index] = (agent, agent.infer_task_variable())
        assert int(agent.predict(np.ones(1, np.float32), deterministic=True)[0]) == index % 2
    _assert_algorithm_2_reads_the_inferred_z(inferred)


def _pearl_on_cartpoles(total: int = 300):
    from sb3_metashape.context import PEARLDQN
    from sb3_metashape.tasks import CartPoles

    train, _ = CartPoles(max_episode_steps=50).split(6, 1, seed=0)
    return PEARLDQN("MlpPolicy", train, meta_batch_size=3, steps_per_task=25, gradient_steps=2, batch_size=8,
                    context_size=8, seed=0, device="cpu").learn(total)


def test_pearl_loss_against_an_independent_computation_on_transitions_that_bootstrap():
    """The TD targets bootstrap from the target network at each task's own z (a z of 0 there gives another loss);
    the KL is summed over the tasks."""
    from sb3_metashape.context import pearl_loss
    from sb3_metashape.meta_dqn.policies import dueling_q

    model = _pearl_on_cartpoles()
    policy = model.policy
    keys = [task.task_id for task in model._meta_batch]
    context, batch = model.replay_buffer.sample(keys, 8), model.replay_buffer.sample(keys, 8)
    assert (batch.dones == 0).any()
    th.manual_seed(5)
    loss, td, kl = pearl_loss(policy, context, batch, len(keys), kl_weight=0.5)
    with th.no_grad():
        mean, variance = policy.posterior(context, len(keys))
        th.manual_seed(5)
        z = (mean + variance.sqrt() * th.randn_like(mean)).repeat_interleave(8, dim=0)
        expected_kl = sum(0.5 * (v + m ** 2 - 1 - v.log()).sum() for m, v in zip(mean, variance))

        def q(net, obs, z_rows):
            value, advantage = net.value_and_advantage(obs, z_rows)
            return dueling_q(value, advantage)

        def td_at(target_z):
            best = q(policy.q_net, batch.next_observations, target_z).argmax(dim=1, keepdim=True)
            bootstrap = q(policy.q_net_target, batch.next_observations, target_z).gather(1, best).flatten()
            y = batch.rewards.flatten() + batch.discounts.flatten() * (1 - batch.dones.flatten()) * bootstrap
            chosen = q(policy.q_net, batch.observations, z).gather(1, batch.actions.long()).flatten()
            return (chosen - y).square().mean()

    assert kl.item() == pytest.approx(expected_kl.item(), rel=1e-5)
    assert td.item() == pytest.approx(td_at(z).item(), rel=1e-5)
    assert td.item() != pytest.approx(td_at(th.zeros_like(z)).item(), rel=1e-4)
    assert loss.item() == pytest.approx(td.item() + 0.5 * kl.item(), rel=1e-6)


def test_meta_testing_draws_a_new_z_at_each_episode_start_not_at_each_step(tmp_path):
    from sb3_metashape.meta_test import PEARLAdaptiveShapingDQN, PEARLMetaTestDQN
    from sb3_metashape.tasks import CartPoles

    _pearl_on_cartpoles(100).save(tmp_path / "pearl.zip")
    env = CartPoles(max_episode_steps=50).task(0).make_env()
    for cls in (PEARLMetaTestDQN, PEARLAdaptiveShapingDQN):
        agent = cls.from_meta(tmp_path / "pearl.zip", env, learning_starts=100, seed=0, device="cpu")
        assert agent.predict(env.reset(seed=0)[0], deterministic=True)[0] in (0, 1)  # a prior z from the start
        draws = []
        infer = agent.infer_task_variable
        agent.infer_task_variable = lambda: draws.append(1) or infer()  # type: ignore[method-assign]
        agent.learn(300)
        assert agent._episode_num >= 5 and len(draws) == 1 + agent._episode_num  # learn's start, then per episode


# --- MQL with MD3QN -----------------------------------------------------------------------------------------------
def test_recent_history_is_the_newest_transitions_oldest_first():
    from sb3_metashape.meta_dqn.buffers import TaskReplayBuffers, recent_rows

    buffers = TaskReplayBuffers(4, TwoArmedBandits().observation_space, TwoArmedBandits().action_space, "cpu",
                                n_steps=1)
    buffers.set_tasks(["a"])
    one = np.ones((1, 1), np.float32)
    for step in range(3):
        buffers.add(one, one, np.zeros((1, 1)), np.array([float(step)]), np.array([True]), [{}])
    assert buffers.recent(["a"], 2).rewards.flatten().tolist() == [1.0, 2.0]
    assert buffers.recent(["a"], 4).rewards.flatten().tolist() == [0.0, 0.0, 1.0, 2.0]  # fewer stored: the oldest
    for step in range(3, 6):  # the ring wraps: rows 0, 1 now hold steps 4, 5
        buffers.add(one, one, np.zeros((1, 1)), np.array([float(step)]), np.array([True]), [{}])
    assert buffers.recent(["a"], 4).rewards.flatten().tolist() == [2.0, 3.0, 4.0, 5.0]
    assert recent_rows(2, True, 4, 4).tolist() == [2, 3, 0, 1]


@pytest.fixture(scope="module")
def mql_on_bandits(tmp_path_factory):
    """MQL meta-trained on the two bandits (seed 0), saved."""
    from sb3_metashape.context import MQLDQN

    model = MQLDQN("MlpPolicy", TwoArmedBandits(), meta_batch_size=2, steps_per_task=20, gradient_steps=50,
                   batch_size=16, history_length=16, meta_sample_size=200, n_steps=1, learning_rate=3e-3,
                   exploration_fraction=0.3, exploration_final_eps=0.5, target_update_interval=100, seed=0,
                   device="cpu").learn(400)
    path = tmp_path_factory.mktemp("mql") / "mql.zip"
    model.save(path)
    return model, path


def test_mqls_history_context_picks_each_tasks_arm_where_one_network_without_it_cannot(mql_on_bandits):
    model, _ = mql_on_bandits
    contexts = {}
    for good in (0, 1):
        key = max((k for k in model.replay_buffer.slots if int(k.rsplit("/", 1)[1]) % 2 == good),
                  key=model.replay_buffer.size)
        with th.no_grad():
            contexts[good] = model.policy.history_context(model.replay_buffer.recent([key], 16), 1)
        assert _greedy_arm(model, contexts[good]) == good
    assert (contexts[0] - contexts[1]).norm() > 0.1


def test_mql_keeps_and_reloads_its_meta_training_sample(mql_on_bandits):
    from sb3_metashape.context import MQLDQN

    model, path = mql_on_bandits
    good = [int(k.rsplit("/", 1)[1]) % 2 for k in model.replay_buffer.slots if model.replay_buffer.size(k) > 0]
    per_task = 200 // len(good)  # meta_sample_size spread over the tasks with data
    assert len(model.meta_histories) == 16 * len(good) and len(model.meta_transitions) == per_task * len(good)
    loaded = MQLDQN.load(path, device="cpu")
    for name in ("observations", "actions", "rewards", "dones", "discounts"):
        th.testing.assert_close(getattr(loaded.meta_transitions, name), getattr(model.meta_transitions, name))
        th.testing.assert_close(getattr(loaded.meta_histories, name), getattr(model.meta_histories, name))
    # each block is its task's: the good arm of the rows' task pays, the other does not
    samples = model.meta_transitions.samples()
    for block, arm in enumerate(good):
        rows = slice(per_task * block, per_task * (block + 1))
        paid = samples.rewards[rows].flatten() == 1
        assert (samples.actions[rows].flatten()[paid] == arm).all()


def test_mql_meta_test_loss_against_an_independent_computation(mql_on_bandits):
    """L_new at the new task's history z + mean(beta * L_meta) at each row's task z + (1 - ESS) / 2 * ||theta -
    theta_meta||^2, with beta the clipped propensity ratio; the proximal term is 0 at theta_meta."""
    from sb3_metashape.context import effective_sample_size
    from sb3_metashape.meta_dqn.policies import dueling_q
    from sb3_metashape.meta_test import MQLMetaTestDQN

    _, path = mql_on_bandits
    agent = MQLMetaTestDQN.from_meta(path, TwoArmedBandits().task(1).make_env(), learning_starts=1000, seed=0,
                                     device="cpu", max_density_ratio=3.0)
    n_tasks = len(agent.meta_histories) // 16
    assert agent.history_length == 16 and len(agent.meta_transitions) == 200 // n_tasks * n_tasks
    agent.learn(30)  # random pulls only
    weights = agent.fit_propensity()
    assert agent.proximal_weight == pytest.approx(1 - effective_sample_size(weights).item(), rel=1e-6)
    assert weights.max().item() <= 3.0
    np.random.seed(1)
    new_rows = np.random.randint(agent.replay_buffer.size(), size=8)
    meta_rows = np.random.randint(len(agent.meta_transitions), size=8)
    np.random.seed(1)
    loss, parts = agent._context_loss(8)
    with th.no_grad():
        def q(net, obs, z):
            return dueling_q(*net.value_and_advantage(obs, z))

        def td(batch, z, w):
            best = q(agent.q_net, batch.next_observations, z).argmax(dim=1, keepdim=True)
            bootstrap = q(agent.q_net_target, batch.next_observations, z).gather(1, best).flatten()
            y = batch.rewards + batch.discounts * (1 - batch.dones) * bootstrap
            chosen = q(agent.q_net, batch.observations, z).gather(1, batch.actions.view(-1, 1)).flatten()
            return (w * (chosen - y).square()).mean()

        new = agent._as_batch(agent.replay_buffer._get_samples(new_rows))
        z_new = agent.policy.history_context(agent.recent_history(), 1).expand(8, -1)
        z_tasks = agent.policy.history_context(agent._as_batch(agent.meta_histories.samples()), n_tasks)
        th.testing.assert_close(agent.meta_task_variables, z_tasks)  # set at the fit, from the saved histories
        meta = agent._as_batch(agent.meta_transitions.samples(th.as_tensor(meta_rows)))
        expected = (td(new, z_new, th.ones(8)) + td(meta, z_tasks[th.as_tensor(meta_rows) // (200 // n_tasks)],
                                                    weights[th.as_tensor(meta_rows)]))
    assert parts["proximal"].item() == pytest.approx(0.0, abs=1e-12)  # no update yet: theta = theta_meta
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    agent.learning_starts = 0
    agent.learn(40, reset_num_timesteps=False)
    assert agent._n_updates > 0
    _, parts = agent._context_loss(8)
    assert parts["proximal"].item() > 0  # theta moved, theta_meta did not


def test_ours_mql_runs_algorithm_2_on_the_history_context(mql_on_bandits, tmp_path):
    from sb3_metashape.meta_test import MQLAdaptiveShapingDQN, MQLMetaTestDQN, PEARLMetaTestDQN

    _, path = mql_on_bandits
    inferred = {}
    for index in (0, 1):
        agent = MQLAdaptiveShapingDQN.from_meta(path, TwoArmedBandits().task(index).make_env(), learning_starts=40,
                                                train_freq=1, batch_size=8, seed=0, device="cpu")
        agent.learn(40)  # random pulls only
        inferred[index] = (agent, agent.infer_task_variable())
        with th.no_grad():
            th.testing.assert_close(inferred[index][1], agent.policy.history_context(agent.recent_history(), 1))
    _assert_algorithm_2_reads_the_inferred_z(inferred)
    agent.save(tmp_path / "agent.zip")
    env = TwoArmedBandits().task(0).make_env()
    with pytest.raises(ValueError, match="takes no task variable z of the kind"):
        PEARLMetaTestDQN.from_meta(path, env)
    with pytest.raises(ValueError, match="takes no task variable z of the kind"):
        MQLMetaTestDQN.from_meta(_pearl_saved(tmp_path), env)


def _pearl_saved(folder):
    path = folder / "pearl.zip"
    _pearl_on_bandits(0, total=40).save(path)
    return path
