import csv

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from sb3_metashape import MetaDQN, NaiveAveragingDQN, Prior
from sb3_metashape.meta_dqn.maml import meta_loss_loop, meta_loss_vmap, stack_batches, unstack_batches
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


def test_vmap_equals_the_loop_on_sampled_batches(splits):
    """On MetaDQN's own sampled batches, the vmap meta-loss gives the loop's value and gradient."""
    train, _ = splits
    model = MetaDQN("MlpPolicy", train, **SMALL).learn(4 * 20)
    assert model.meta_gradient == "vmap"  # the default
    np.random.seed(123)
    task_ids = [t.task_id for t in model._meta_batch]
    batches = unstack_batches(model._td_batches(model.replay_buffer.sample(task_ids * 2, 16), 8))
    params = dict(model.q_net.named_parameters())
    loop_loss, _ = meta_loss_loop(model.q_net, params, batches[:4], batches[4:], model.inner_learning_rate)
    fast_loss, _ = meta_loss_vmap(model.q_net, params, stack_batches(batches[:4]), stack_batches(batches[4:]),
                                  model.inner_learning_rate)
    assert fast_loss.item() == pytest.approx(loop_loss.item(), rel=1e-6)
    g_loop = th.autograd.grad(loop_loss, list(params.values()))
    g_fast = th.autograd.grad(fast_loss, list(params.values()))
    for a, b in zip(g_loop, g_fast):
        assert th.allclose(a, b, atol=1e-6)


@pytest.mark.parametrize("policy", ["MlpPolicy", "CnnPolicy"])
def test_vmap_and_loop_runs_take_the_same_updates(policy):
    """A short run with each form from the same seed: the same data, updates and (to float32 rounding) weights."""
    tasks = CartPoles().split(8, 1, seed=0)[0] if policy == "MlpPolicy" else GridMazes(size=5).split(8, 1, seed=0)[0]
    settings = dict(SMALL, gradient_steps=2, learning_starts=0)
    models = {form: MetaDQN(policy, tasks, meta_gradient=form, **settings).learn(4 * 20 * 2)
              for form in ("vmap", "loop")}
    assert models["vmap"]._n_updates == models["loop"]._n_updates == 4
    start = MetaDQN(policy, tasks, **settings)
    moved = False
    for (name, a), b, c in zip(state(models["vmap"]).items(), state(models["loop"]).values(), state(start).values()):
        assert th.allclose(a, b, atol=1e-5), (name, (a - b).abs().max())
        moved = moved or not th.equal(a, c)
    assert moved


@pytest.mark.parametrize("form", ["auto", "analytic", "batched", "fast"])
def test_meta_gradient_is_vmap_or_loop(splits, form):
    with pytest.raises(ValueError, match=r"meta_gradient must be one of \['loop', 'vmap'\]"):
        MetaDQN("MlpPolicy", splits[0], meta_gradient=form)


def test_a_model_saved_with_an_unknown_form_is_refused_on_load(splits, tmp_path):
    train, _ = splits
    model = MetaDQN("MlpPolicy", train, **SMALL)
    model.meta_gradient = "auto"  # a form this package does not have
    model.save(tmp_path / "old.zip")
    with pytest.raises(ValueError, match=r"meta_gradient must be one of \['loop', 'vmap'\], got 'auto'"):
        MetaDQN.load(tmp_path / "old.zip")


def test_naive_averaging_uses_one_shared_buffer_and_no_inner_step(splits):
    train, _ = splits
    model = NaiveAveragingDQN("MlpPolicy", train, **SMALL).learn(4 * 20 * 3)
    assert list(model.replay_buffer.slots) == ["env0", "env1", "env2", "env3"]  # env columns, not tasks
    assert model.replay_buffer.size() == model.num_timesteps
    assert model._n_updates == 9  # the same number of updates as MetaDQN with these settings
    meta = MetaDQN("MlpPolicy", train, **SMALL).learn(4 * 20 * 3)
    assert meta._n_updates == model._n_updates and meta.num_timesteps == model.num_timesteps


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
