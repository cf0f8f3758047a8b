import csv

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from sb3_metashape import MetaDQN, NaiveAveragingDQN, Prior
from sb3_metashape.meta_dqn.maml import meta_loss_loop, stack_batches, unstack_batches
from sb3_metashape.meta_dqn.meta_dqn import META_LOSSES
from sb3_metashape.tasks import CartPoles, GridMazes

SMALL = dict(meta_batch_size=4, steps_per_task=20, gradient_steps=3, batch_size=16, buffer_size=2_000,
             target_update_interval=200, seed=0)


@pytest.fixture(scope="module")
def splits():
    return CartPoles().split(12, 3, seed=0)


def state(model):
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


def test_learn_logs_sb3_keys_and_counts(splits, tmp_path):
    train, _ = splits
    model = MetaDQN("MlpPolicy", train, **SMALL)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(4 * 20 * 5)
    assert model.meta_iterations == 5
    assert model.num_timesteps == 400
    assert model._n_updates == 15
    with open(tmp_path / "progress.csv") as handle:
        keys = set(csv.DictReader(handle).fieldnames)
    assert {"train/inner_loss", "train/outer_loss", "time/fps", "rollout/exploration_rate"} <= keys


def test_one_buffer_per_task_holds_that_tasks_data(splits):
    train, _ = splits
    model = MetaDQN("MlpPolicy", train, **SMALL).learn(4 * 20 * 6)
    buffers = model.replay_buffer
    assert set(buffers.slots) <= {task.task_id for task in train}
    assert buffers.size() == model.num_timesteps
    # each stored transition of a task replays with that task's dynamics: the next state follows from the state
    for task_id, slot in buffers.slots.items():
        task = train.task(int(task_id.split("/")[-1]))
        env = task.make_env().unwrapped
        n = buffers.size(task_id)
        assert n % 20 == 0  # whole iterations of steps_per_task
        for i in range(0, n, max(1, n // 5)):
            if buffers.dones[slot, i]:
                continue
            env.state = buffers.observations[slot, i].astype(np.float64)
            next_obs, *_ = env.step(int(buffers.actions[slot, i, 0]))
            np.testing.assert_allclose(next_obs, buffers.next_observations[slot, i], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("form", ["analytic", "batched", "vmap"])
def test_meta_gradient_forms_equal_the_loop_on_sampled_batches(splits, form):
    """On MetaDQN's own sampled batches, each fast form of the meta-loss gives the loop's value and gradient."""
    train, _ = splits
    model = MetaDQN("MlpPolicy", train, meta_gradient=form, **SMALL).learn(4 * 20)
    np.random.seed(123)
    task_ids = [t.task_id for t in model._meta_batch]
    batches = unstack_batches(model._td_batches(model.replay_buffer.sample(task_ids * 2, 16), 8))
    params = dict(model.q_net.named_parameters())
    loop_loss, _ = meta_loss_loop(model.q_net, params, batches[:4], batches[4:], model.inner_learning_rate)
    fast_loss, _ = META_LOSSES[form](model.q_net, params, stack_batches(batches[:4]), stack_batches(batches[4:]),
                                     model.inner_learning_rate)
    assert fast_loss.item() == pytest.approx(loop_loss.item(), rel=1e-6)
    g_loop = th.autograd.grad(loop_loss, list(params.values()))
    g_fast = th.autograd.grad(fast_loss, list(params.values()))
    for a, b in zip(g_loop, g_fast):
        assert th.allclose(a, b, atol=1e-6)


def test_auto_meta_gradient_picks_the_fastest_covered_form():
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class Custom(BaseFeaturesExtractor):
        def __init__(self, space):
            super().__init__(space, 4)
            self.net = th.nn.Sequential(th.nn.Flatten(), th.nn.Linear(int(np.prod(space.shape)), 4), th.nn.LayerNorm(4))

        def forward(self, obs):
            return self.net(obs)

    cartpoles = CartPoles().split(4, 1, seed=0)[0]
    mazes = GridMazes(size=5).split(4, 1, seed=0)[0]
    assert MetaDQN("MlpPolicy", cartpoles, meta_batch_size=2)._meta_gradient_form() == "analytic"
    tanh = MetaDQN("MlpPolicy", cartpoles, meta_batch_size=2, policy_kwargs={"activation_fn": th.nn.Tanh})
    assert tanh._meta_gradient_form() == "batched"
    assert MetaDQN("CnnPolicy", mazes, meta_batch_size=2)._meta_gradient_form() == "vmap"
    custom = MetaDQN("MlpPolicy", cartpoles, meta_batch_size=2, policy_kwargs={"features_extractor_class": Custom})
    assert custom._meta_gradient_form() == "vmap"
    assert MetaDQN("MlpPolicy", cartpoles, meta_batch_size=2, meta_gradient="loop")._meta_gradient_form() == "loop"
    with pytest.raises(ValueError, match="'analytic' covers ReLU MLPs"):
        MetaDQN("CnnPolicy", mazes, meta_batch_size=2, meta_gradient="analytic")
    with pytest.raises(ValueError, match="'batched' does not cover"):
        MetaDQN("MlpPolicy", cartpoles, meta_batch_size=2, meta_gradient="batched",
                policy_kwargs={"features_extractor_class": Custom})


def test_naive_averaging_uses_one_shared_buffer_and_no_inner_step(splits):
    train, _ = splits
    model = NaiveAveragingDQN("MlpPolicy", train, **SMALL).learn(4 * 20 * 3)
    assert list(model.replay_buffer.slots) == ["env0", "env1", "env2", "env3"]  # env columns, not tasks
    assert model.replay_buffer.size() == model.num_timesteps
    assert model._n_updates == 9  # the same number of updates as MetaDQN with these settings
    meta = MetaDQN("MlpPolicy", train, **SMALL).learn(4 * 20 * 3)
    assert meta._n_updates == model._n_updates and meta.num_timesteps == model.num_timesteps


def test_naive_averaging_closed_form_update_is_autograds(splits, monkeypatch):
    """On the CPU naive averaging takes its gradient from the closed form, as MetaDQN does: one update gives the
    parameters that autograd's gradient gives from the same state and batch."""
    import copy

    import sb3_metashape.meta_dqn.naive_averaging as naive_averaging

    train, _ = splits
    model = NaiveAveragingDQN("MlpPolicy", train, **SMALL).learn(4 * 20 * 3)
    state = copy.deepcopy((model.policy.state_dict(), model.policy.optimizer.state_dict()))
    calls = []
    real = naive_averaging.analytic_td_gradient
    monkeypatch.setattr(naive_averaging, "analytic_td_gradient", lambda *a: calls.append(1) or real(*a))
    after = {}
    for closed_form in (True, False):
        model.policy.load_state_dict(state[0])
        model.policy.optimizer.load_state_dict(copy.deepcopy(state[1]))  # Adam steps its loaded state in place
        monkeypatch.setattr(NaiveAveragingDQN, "_closed_form_gradient", lambda self, ok=closed_form: ok)
        np.random.seed(7)  # the same batch
        model.train(1, 16)
        after[closed_form] = {k: v.clone() for k, v in model.q_net.state_dict().items()}
    assert len(calls) == 1
    moved = False
    for name, value in after[True].items():
        assert th.allclose(value, after[False][name], atol=1e-6), name
        moved = moved or not th.equal(value, state[0][f"q_net.{name}"])
    assert moved


def test_save_load_round_trip(splits, tmp_path):
    train, test = splits
    model = MetaDQN("MlpPolicy", train, **SMALL).learn(4 * 20 * 2)
    model.save(tmp_path / "meta.zip")
    loaded = MetaDQN.load(tmp_path / "meta.zip")
    obs = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    assert np.array_equal(model.prior()(obs), loaded.prior()(obs))
    assert loaded.inner_learning_rate == model.inner_learning_rate
    assert len(loaded.task_sampler) == len(train)


def test_prior_export(splits, tmp_path):
    train, _ = splits
    model = MetaDQN("MlpPolicy", train, **SMALL).learn(4 * 20)
    prior = model.save_prior(tmp_path / "prior.pt")
    loaded = Prior.load(tmp_path / "prior.pt")
    obs = np.random.default_rng(1).normal(size=(20, 4)).astype(np.float32)
    expected = model.policy.value(th.as_tensor(obs)).detach().numpy()
    np.testing.assert_allclose(loaded(obs), expected, rtol=1e-5, atol=1e-6)
    assert loaded.gamma == model.gamma == train.gamma
    assert loaded.metadata["algorithm"] == "MetaDQN"
    assert loaded.metadata["config"]["meta_batch_size"] == 4
    assert prior.observation_space == train.observation_space


class StopAfter(BaseCallback):
    def __init__(self, steps):
        super().__init__()
        self.steps = steps

    def _on_step(self):
        return self.num_timesteps < self.steps


def test_checkpoint_resume_continues_exactly(splits, tmp_path):
    train, _ = splits
    total = 4 * 20 * 6
    uninterrupted = MetaDQN("MlpPolicy", train, **SMALL).learn(total)

    path = tmp_path / "ckpt.pkl"
    interrupted = MetaDQN("MlpPolicy", train, **SMALL)
    interrupted.learn(total, checkpoint_path=path, checkpoint_interval=2, callback=StopAfter(4 * 20 * 3 + 40))
    assert interrupted.meta_iterations == 3  # stopped in the middle of the 4th iteration
    resumed = MetaDQN.load_checkpoint(path)
    assert resumed.meta_iterations == 2
    resumed.learn(total - resumed.num_timesteps, reset_num_timesteps=False)
    assert resumed.num_timesteps == uninterrupted.num_timesteps
    for (name, a), b in zip(state(uninterrupted).items(), state(resumed).values()):
        assert th.equal(a, b), name


def test_bad_arguments(splits, tmp_path):
    train, _ = splits
    with pytest.raises(ValueError, match="meta_gradient"):
        MetaDQN("MlpPolicy", train, meta_gradient="fast")
    with pytest.raises(ValueError, match="cannot draw"):
        MetaDQN("MlpPolicy", train, meta_batch_size=50)
    (tmp_path / "junk.pkl").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        MetaDQN.load_checkpoint(tmp_path / "junk.pkl")
