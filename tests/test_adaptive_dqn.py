"""Algorithm 2 (eq. 10 / eq. 11) against hand computations."""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_metashape import AdaptiveShapingDQN, MetaDQN, VanillaMAMLDQN
from sb3_metashape.meta_test.adaptive_dqn import shaped_n_step_reward
from sb3_metashape.shaping.wrappers import shaped_reward
from sb3_metashape.tasks import CartPoles

GAMMA = 0.9
SGD = dict(optimizer_class=th.optim.SGD)


def filled_model(n_steps=1, **kwargs):
    model = AdaptiveShapingDQN("MlpPolicy", gym.make("CartPole-v1"), gamma=GAMMA, n_steps=n_steps,
                               learning_starts=10_000, learning_rate=0.05, policy_kwargs=SGD, seed=0,
                               target_update_interval=10_000, **kwargs)
    model.learn(300)  # random data only: learning_starts is not reached
    np.random.seed(0)
    return model, model._sample_batch(64)


def numpy_heads(net, obs):
    """Independent forward pass of the MLP trunk and heads in numpy: (V, A)."""
    weights = [m for m in net.trunk if isinstance(m, th.nn.Linear)]
    x = obs.numpy().astype(np.float64)
    for layer in weights:
        x = np.maximum(x @ layer.weight.detach().numpy().T + layer.bias.detach().numpy(), 0.0)
    v = x @ net.value_head.weight.detach().numpy().T[:, 0] + net.value_head.bias.item()
    a = x @ net.advantage_head.weight.detach().numpy().T + net.advantage_head.bias.detach().numpy()
    return v, a


def test_eq10_loss_matches_hand_computation():
    model, batch = filled_model()
    v, a = numpy_heads(model.q_net, batch.observations)
    v_next, a_next = numpy_heads(model.q_net, batch.next_observations)
    _, a_next_target = numpy_heads(model.q_net_target, batch.next_observations)
    r, d = batch.rewards.numpy(), batch.dones.numpy()
    shaped = np.asarray(shaped_reward(r, v, v_next, d.astype(bool), GAMMA))  # Definition 1, one step
    greedy = a_next.argmax(1)
    target = shaped + GAMMA * (1 - d) * a_next_target[np.arange(64), greedy]
    chosen = a[np.arange(64), batch.actions.numpy()]
    expected = np.mean((target - chosen) ** 2)
    assert model.advantage_loss(batch).item() == pytest.approx(expected, rel=1e-5)


def test_eq11_loss_matches_hand_computation_and_y_is_fixed():
    model, batch = filled_model()
    v, a = numpy_heads(model.q_net, batch.observations)
    y = a.max(1) + v
    loss = model.value_loss(batch)
    assert loss.item() == pytest.approx(np.mean((v - y) ** 2), rel=1e-5)
    loss.backward()
    # y carries no gradient: the advantage head gets none, and dL/dV = 2 (V - y) / n with y constant
    assert model.q_net.advantage_head.weight.grad is None
    value = model.q_net.value(batch.observations)
    y_const = th.as_tensor(y, dtype=th.float32)
    manual = th.autograd.grad(((value - y_const) ** 2).mean(), model.q_net.value_head.bias)[0]
    assert th.allclose(model.q_net.value_head.bias.grad, manual, atol=1e-6)


def params_of(module):
    return [p.detach().clone() for p in module.parameters()]


def changed(before, module):
    return any(not th.equal(a, b) for a, b in zip(before, module.parameters()))


def test_each_step_touches_only_its_head():
    model, batch = filled_model()
    net = model.q_net
    v_head, a_head, trunk = params_of(net.value_head), params_of(net.advantage_head), params_of(net.trunk)
    model._gradient_step(model.advantage_loss(batch))  # eq. 10
    assert changed(a_head, net.advantage_head) and changed(trunk, net.trunk)
    assert not changed(v_head, net.value_head)
    a_head, trunk = params_of(net.advantage_head), params_of(net.trunk)
    model._gradient_step(model.value_loss(batch))  # eq. 11
    assert changed(v_head, net.value_head) and changed(trunk, net.trunk)
    assert not changed(a_head, net.advantage_head)


def test_with_frozen_v_the_a_update_is_q_learning_on_the_shaped_reward():
    """SGD on eq. 10 == an SGD Q-learning step where Q := A and rewards are shaped by the (fixed) V head."""
    model, batch = filled_model()
    reference = copy.deepcopy(model.q_net)
    optimizer = th.optim.SGD(reference.parameters(), lr=0.05)
    with th.no_grad():
        v = reference.value(batch.observations)
        v_next = reference.value(batch.next_observations)
        shaped = batch.rewards + GAMMA * (1 - batch.dones) * v_next - v
        _, a_next = reference.value_and_advantage(batch.next_observations)
        _, a_next_target = model.q_net_target.value_and_advantage(batch.next_observations)
        q_next = a_next_target.gather(1, a_next.argmax(1, keepdim=True)).squeeze(1)
        target = shaped + GAMMA * (1 - batch.dones) * q_next
    _, a = reference.value_and_advantage(batch.observations)
    th.nn.functional.mse_loss(a.gather(1, batch.actions[:, None]).squeeze(1), target).backward()
    th.nn.utils.clip_grad_norm_(reference.parameters(), model.max_grad_norm)
    optimizer.step()
    model._gradient_step(model.advantage_loss(batch))
    for p, q in zip(model.q_net.parameters(), reference.parameters()):
        assert th.allclose(p, q, atol=1e-7)


def test_multi_step_shaping_telescopes():
    rng = np.random.default_rng(0)
    rewards, values = rng.normal(size=3), rng.normal(size=4)  # r_0..r_2, V(s_0)..V(s_3)
    for terminated_at in (None, 1):  # window of 3 steps, or termination after the 2nd step
        m = 3 if terminated_at is None else terminated_at + 1
        per_step = sum(GAMMA**k * shaped_reward(rewards[k], values[k], values[k + 1],
                                               k == terminated_at, GAMMA) for k in range(m))
        n_step_reward = sum(GAMMA**k * rewards[k] for k in range(m))
        done = float(terminated_at is not None)
        f64 = dict(dtype=th.float64)
        telescoped = shaped_n_step_reward(th.tensor(n_step_reward, **f64), th.tensor(values[0], **f64),
                                          th.tensor(values[m], **f64), th.tensor(done, **f64),
                                          th.tensor(GAMMA**m, **f64))
        assert telescoped.item() == pytest.approx(per_step, abs=1e-12)


@pytest.fixture(scope="module")
def meta_model(tmp_path_factory):
    train, test = CartPoles().split(8, 2, seed=0)
    model = MetaDQN("MlpPolicy", train, meta_batch_size=4, steps_per_task=25, gradient_steps=2, seed=0).learn(400)
    path = tmp_path_factory.mktemp("meta") / "meta.zip"
    model.save(path)
    return model, path, test


@pytest.mark.parametrize("cls", [AdaptiveShapingDQN, VanillaMAMLDQN])
def test_from_meta_starts_at_theta_and_learns(meta_model, cls, tmp_path):
    meta, path, test = meta_model
    for source in (meta, path):
        model = cls.from_meta(source, test[0].make_env(), seed=0, learning_starts=50)
        for (name, a), b in zip(meta.policy.state_dict().items(), model.policy.state_dict().values()):
            assert th.equal(a, b), name
    assert model.gamma == meta.gamma and model.n_steps == meta.multi_step
    model.learn(300)
    assert model._n_updates > 0
    model.save(tmp_path / "adapted.zip")
    loaded = cls.load(tmp_path / "adapted.zip")
    obs = np.random.default_rng(0).normal(size=(30, 4)).astype(np.float32)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


def test_from_meta_rejects_another_action_space(meta_model):
    meta, _, test = meta_model
    from sb3_metashape.tasks import ContinuousCartPoles

    with pytest.raises(ValueError, match="action space"):
        AdaptiveShapingDQN.from_meta(meta, ContinuousCartPoles().task(test[0].index).make_env())


def test_from_meta_loads_the_class_that_was_saved(tmp_path):
    """A NAIVE AVERAGING zip is loaded as a NaiveAveragingDQN (not as a MetaDQN); another algorithm's zip is refused."""
    from stable_baselines3 import DQN

    from sb3_metashape import NaiveAveragingDQN
    from sb3_metashape.common.saved import saved_algorithm, subclasses
    from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN

    train, test = CartPoles().split(4, 1, seed=0)
    naive = NaiveAveragingDQN("MlpPolicy", train, meta_batch_size=2, steps_per_task=10, batch_size=8, seed=0)
    meta = MetaDQN("MlpPolicy", train, meta_batch_size=2, steps_per_task=10, batch_size=8, seed=0)
    for model in (naive, meta):
        model.save(tmp_path / f"{type(model).__name__}.zip")
        assert saved_algorithm(tmp_path / f"{type(model).__name__}.zip", subclasses(MultiTaskDQN)) is type(model)
    # without the suffix, as SB3's load
    assert saved_algorithm(tmp_path / "NaiveAveragingDQN", subclasses(MultiTaskDQN)) is NaiveAveragingDQN
    adapted = AdaptiveShapingDQN.from_meta(tmp_path / "NaiveAveragingDQN.zip", test[0].make_env(), seed=0)
    for (name, a), b in zip(naive.policy.state_dict().items(), adapted.policy.state_dict().values()):
        assert th.equal(a, b), name
    DQN("MlpPolicy", "CartPole-v1").save(tmp_path / "dqn.zip")
    with pytest.raises(ValueError, match=r"dqn.zip is not a saved (MQLDQN or )?MetaDQN or NaiveAveragingDQN"):
        AdaptiveShapingDQN.from_meta(tmp_path / "dqn.zip", test[0].make_env())
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.zip is not a saved Stable-Baselines3 model"):
        AdaptiveShapingDQN.from_meta(tmp_path / "junk.zip", test[0].make_env())


def test_value_head_update_keeps_eq11_out_of_the_trunk():
    model, batch = filled_model(value_update="value_head")
    paper, _ = filled_model()  # the same seed and data
    loss = model.value_loss(batch)
    assert loss.item() == pytest.approx(paper.value_loss(batch).item(), rel=1e-6)  # the same eq. 11 value
    loss.backward()
    assert all(p.grad is None for p in model.q_net.trunk.parameters())
    assert all(p.grad is None for p in model.q_net.advantage_head.parameters())
    assert all(p.grad.abs().sum() > 0 for p in model.q_net.value_head.parameters())
    paper.value_loss(batch).backward()  # eq. 11 as written reaches the trunk
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in paper.q_net.trunk.parameters())


def test_value_update_is_checked_and_saved(tmp_path):
    with pytest.raises(ValueError, match="value_update"):
        AdaptiveShapingDQN("MlpPolicy", gym.make("CartPole-v1"), value_update="trunk")
    with pytest.raises(ValueError, match="dueling"):
        AdaptiveShapingDQN("MlpPolicy", gym.make("CartPole-v1"), value_update="value_head",
                           policy_kwargs={"dueling": False})
    model = AdaptiveShapingDQN("MlpPolicy", gym.make("CartPole-v1"), value_update="value_head")
    model.save(tmp_path / "model.zip")
    assert AdaptiveShapingDQN.load(tmp_path / "model.zip").value_update == "value_head"
