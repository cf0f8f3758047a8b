"""POLICY-BASED MAML and NORML: the inner step against an explicit REINFORCE sum, meta-gradients against finite
differences, TRPO's KL bound, meta-learning on two-armed bandits, NORML's learned advantage in place of the rewards,
the meta-testing agent and the registry entry."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from torch import nn

from stable_baselines3.common.utils import set_random_seed

from sb3_metashape.experiments.config import load_config, merge
from sb3_metashape.experiments.domains import get_domain
from sb3_metashape.experiments.methods import CHECKPOINT_FILE, MODEL_FILE, PolicyGradientMetaTraining
from sb3_metashape.experiments.runner import META_TRAIN, Job
from sb3_metashape.lirpg import LIRPGMeta
from sb3_metashape.meta_test import PolicyGradient
from sb3_metashape.policy_maml import NoRML, PolicyMAML
from sb3_metashape.policy_maml.maml_rl import (
    MetaObjective,
    PGBatch,
    adapted_params,
    inner_step,
    trpo_step,
)
from sb3_metashape.tasks import CartPoles, TaskSampler, TaskSet

from bandits import TwoArmedBandits


def _batch(generator: th.Generator, k: int | None, t: int, obs_dim: int = 3) -> PGBatch:
    shape = (t,) if k is None else (k, t)
    return PGBatch(th.randn(*shape, obs_dim, generator=generator, dtype=th.float64),
                   th.randint(0, 2, shape, generator=generator),
                   th.randn(*shape, generator=generator, dtype=th.float64))


def _tiny_policy(seed: int = 0) -> nn.Module:
    th.manual_seed(seed)
    return nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2)).double()


def test_inner_step_is_one_reinforce_step_on_the_trajectory():
    generator = th.Generator().manual_seed(0)
    net = nn.Linear(3, 2, bias=False).double()
    batch = _batch(generator, None, 5)
    alpha = 0.3
    phi = inner_step(net, dict(net.named_parameters()), batch, alpha)
    # REINFORCE by hand: grad_W log softmax(W s)_a = (e_a - pi(s)) s^T, averaged over the steps with weights A_t
    w = net.weight.detach()
    expected = w.clone()
    for s, a, advantage in zip(*batch):
        pi = th.softmax(w @ s, dim=0)
        expected += alpha / 5 * advantage * th.outer(th.eye(2, dtype=th.float64)[a] - pi, s)
    th.testing.assert_close(phi["weight"], expected)


def test_meta_gradient_through_the_inner_step_matches_finite_differences():
    generator = th.Generator().manual_seed(1)
    net = _tiny_policy()
    pre, post = _batch(generator, 2, 6), _batch(generator, 2, 6)
    params = dict(net.named_parameters())
    objective = MetaObjective(net, pre, post, alpha=0.5)
    loss, _ = objective(params)
    grads = th.autograd.grad(loss, list(params.values()))
    first_order = th.autograd.grad(MetaObjective(net, pre, post, 0.5, first_order=True)(params)[0],
                                   list(params.values()))
    eps = 1e-6
    for (name, p), g, g_first in zip(params.items(), grads, first_order):
        numeric = th.zeros_like(p)
        for index in np.ndindex(*p.shape):
            values = {}
            for sign in (1, -1):
                shifted = {n: q.detach().clone().requires_grad_(True) for n, q in params.items()}
                with th.no_grad():
                    shifted[name][index] += sign * eps
                values[sign] = objective(shifted)[0].item()
            numeric[index] = (values[1] - values[-1]) / (2 * eps)
        th.testing.assert_close(g, numeric, atol=1e-7, rtol=1e-5)
        if name == "0.weight":  # the second-order term matters: the first-order gradient is another one
            assert (g - g_first).abs().max() > 1e-3


def test_a_trpo_step_stays_inside_its_trust_region_and_lowers_the_surrogate():
    generator = th.Generator().manual_seed(2)
    net = _tiny_policy(1)
    pre, post = _batch(generator, 3, 8), _batch(generator, 3, 8)
    params = dict(net.named_parameters())
    objective = MetaObjective(net, pre, post, alpha=0.5)
    before_logits = objective.post_logits(params).detach()
    loss_before = objective(params)[0].item()
    new, stats = trpo_step(objective, params, max_kl=0.01)
    assert stats.accepted
    after = {n: p.clone().requires_grad_(True) for n, p in new.items()}
    measured = th.distributions.kl_divergence(  # computed by torch, not by the KL the line search used
        th.distributions.Categorical(logits=before_logits),
        th.distributions.Categorical(logits=objective.post_logits(after).detach())).mean().item()
    assert 0.001 < measured <= 0.01
    assert objective(after)[0].item() < loss_before


def _good_arm_after_one_step(model: PolicyMAML, sampler: TaskSampler, seed: int) -> float:
    """P(good arm) after one inner step on 20 pulls, averaged over both tasks and 10 draws of the pulls."""
    th.manual_seed(seed)
    theta = dict(model.actor.named_parameters())
    obs = th.ones(20, 1)
    probabilities = []
    for good in (0, 1):
        for _ in range(10):
            with th.no_grad():
                actions = th.distributions.Categorical(logits=model.actor(obs)).sample()
                advantages = (actions == good).float() - model.policy.predict_values(obs).flatten()
                advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)  # as in meta-training
            phi = adapted_params(model.actor, theta, PGBatch(obs[None], actions[None], advantages[None]),
                                 model.inner_learning_rate)
            phi = {name: p[0] for name, p in phi.items()}
            logits = th.func.functional_call(model.actor, phi, (obs[:1],))
            probabilities.append(th.softmax(logits, -1)[0, good].item())
    return float(np.mean(probabilities))


def test_on_bandits_one_step_from_the_meta_learned_theta_beats_one_from_a_random_init():
    sampler = TwoArmedBandits()
    kwargs = dict(meta_batch_size=2, steps_per_task=40, seed=0,
                  device="cpu", policy_kwargs={"net_arch": [16]})
    random_init = PolicyMAML("MlpPolicy", sampler, **kwargs)
    meta = PolicyMAML("MlpPolicy", sampler, **kwargs).learn(2 * 40 * 40)
    before, after = _good_arm_after_one_step(random_init, sampler, 0), _good_arm_after_one_step(meta, sampler, 0)
    assert after > before + 0.2, (before, after)  # seeds 0-2: 0.56 against 0.83-0.99


def test_meta_training_counts_and_the_policy_gradient_agent_from_its_theta(tmp_path):
    train, test = CartPoles(max_episode_steps=50).split(6, 1, seed=0)
    model = PolicyMAML("MlpPolicy", train, meta_batch_size=3, steps_per_task=20, gradient_steps=2, seed=0,
                       device="cpu").learn(300)
    assert (model.num_timesteps, model._n_updates) == (300, 10)  # as MetaDQN: 5 iterations x 2 updates
    model.save(tmp_path / "policy_maml.zip")
    agent = PolicyGradient.from_meta(tmp_path / "policy_maml.zip", test[0].make_env(), n_steps=4,
                                     learning_starts=20, seed=0, device="cpu")
    assert agent.learning_rate == model.inner_learning_rate
    for name, value in model.policy.state_dict().items():
        th.testing.assert_close(agent.policy.state_dict()[name], value)
    agent.learn(100)
    assert agent._n_updates == (100 - 20) // 4  # no update before learning_starts, then one per 4 env steps
    with pytest.raises(ValueError, match="meta-trained on observations"):
        PolicyGradient.from_meta(tmp_path / "policy_maml.zip", TwoArmedBandits().task(0).make_env(), device="cpu")


def test_the_policy_maml_section_is_part_of_only_its_own_jobs_keys():
    config = load_config("cartpoles", "smoke")
    other = merge(config, {"policy_maml": {"inner_learning_rate": 0.2}})
    for method, changes in (("policy_maml", True), ("ours", False)):
        jobs = [Job(META_TRAIN, "cartpoles", method, 0, c, train_indices=(1, 2)) for c in (config, other)]
        assert (jobs[0].key != jobs[1].key) == changes, method


def test_norml_meta_gradient_reaches_its_learned_advantage_and_matches_finite_differences():
    generator = th.Generator().manual_seed(3)
    net = _tiny_policy(2)
    th.manual_seed(3)
    advantage = nn.Linear(3 + 2 + 3, 1).double()  # A_psi(s, a, s') on [s, onehot(a), s']

    def inner_advantages(params, batch, next_obs):
        inputs = th.cat([batch.observations, nn.functional.one_hot(batch.actions, 2).double(), next_obs], -1)
        psi = {name[len("advantage."):]: p for name, p in params.items() if name.startswith("advantage.")}
        return th.func.functional_call(advantage, psi, (inputs,)).squeeze(-1)

    pre, post = _batch(generator, 2, 6), _batch(generator, 2, 6)
    pre_next = th.randn(2, 6, 3, generator=generator, dtype=th.float64)
    params = {**dict(net.named_parameters()), **{"advantage." + n: p for n, p in advantage.named_parameters()}}
    objective = MetaObjective(net, pre, post, 0.5, inner_advantages=inner_advantages, inner_inputs=(pre_next,))
    loss, _ = objective(params)
    grad = th.autograd.grad(loss, [params["advantage.weight"]])[0]
    assert grad.abs().max() > 1e-4  # psi is meta-learned through the inner step
    eps = 1e-6
    for index in np.ndindex(*grad.shape):
        values = {}
        for sign in (1, -1):
            shifted = {n: q.detach().clone().requires_grad_(True) for n, q in params.items()}
            with th.no_grad():
                shifted["advantage.weight"][index] += sign * eps
            values[sign] = objective(shifted)[0].item()
        assert grad[index].item() == pytest.approx((values[1] - values[-1]) / (2 * eps), abs=1e-7, rel=1e-5)
    rewards_changed = pre._replace(advantages=pre.advantages * -3)  # the rewards' advantages do not enter
    other = MetaObjective(net, rewards_changed, post, 0.5, inner_advantages=inner_advantages,
                          inner_inputs=(pre_next,))
    th.testing.assert_close(other.post_logits(params), objective.post_logits(params))


class _Recorder(nn.Module):
    """A 'learned advantage' that keeps what it was asked about and answers s'[0] - s[0]."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[tuple[np.ndarray, np.ndarray]] = []

    def forward(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        self.seen.append((obs.numpy().reshape(-1, obs.shape[-1]), next_obs.numpy().reshape(-1, obs.shape[-1])))
        return next_obs[..., 0] - obs[..., 0]


class _Transitions(gym.Wrapper):
    """Keeps every (s, s') the env produced, the terminal s' at an episode's end; rewards scaled by ``scale``."""

    def __init__(self, env: gym.Env, scale: float = 1.0) -> None:
        super().__init__(env)
        self.scale, self.pairs, self.last = scale, [], None

    def reset(self, **kwargs):
        self.last, info = self.env.reset(**kwargs)
        return self.last, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.pairs.append((self.last, obs))
        self.last = obs
        return obs, self.scale * reward, terminated, truncated, info


def test_norml_meta_testing_reads_s_next_and_never_the_rewards():
    task = CartPoles(max_episode_steps=7).split(2, 1, seed=0)[1][0]
    final = {}
    for scale in (1.0, -5.0):
        for learned in (True, False):
            env = _Transitions(task.make_env(), scale)
            recorder = _Recorder() if learned else None
            agent = PolicyGradient("MlpPolicy", env, n_steps=4, learned_advantage=recorder, seed=0, device="cpu")
            agent.learn(40)
            final[scale, learned] = th.nn.utils.parameters_to_vector(agent.policy.parameters()).detach()
            if learned:  # every (s, s') asked about is a real transition, terminal ones included (7-step episodes)
                asked = np.concatenate([np.concatenate(pair, axis=1) for pair in recorder.seen])
                real = np.array([np.concatenate(pair) for pair in env.pairs[: len(asked)]])
                np.testing.assert_allclose(asked, real, rtol=1e-6)
    th.testing.assert_close(final[1.0, True], final[-5.0, True])  # NORML: the rewards change nothing
    assert not th.allclose(final[1.0, False], final[-5.0, False])  # from the rewards: they do


def test_policy_gradient_learns_a_bandit_from_scratch():
    """The meta-test learner itself: SGD steps on 4 pulls each find the good arm of a bandit."""
    agent = PolicyGradient("MlpPolicy", TwoArmedBandits().task(1).make_env(), n_steps=4, seed=0, device="cpu",
                           policy_kwargs={"net_arch": [16]})
    obs = th.ones(1, 1)
    before = th.softmax(agent.policy.get_distribution(obs).distribution.logits, -1)[0, 1].item()
    agent.learn(400)  # 100 updates
    after = th.softmax(agent.policy.get_distribution(obs).distribution.logits, -1)[0, 1].item()
    assert before == pytest.approx(0.5, abs=0.05) and after > 0.9


def test_norml_learns_its_advantage_saves_it_and_meta_tests_with_it(tmp_path):
    train, test = CartPoles(max_episode_steps=50).split(6, 1, seed=0)
    model = NoRML("MlpPolicy", train, meta_batch_size=3, steps_per_task=20, gradient_steps=2, seed=0, device="cpu")
    assert {n for n in model._meta_parameters() if n.startswith("advantage.")} == {
        "advantage." + n for n, _ in model.advantage_net.named_parameters()}
    before = th.nn.utils.parameters_to_vector(model.advantage_net.parameters()).clone()
    model.learn(300)
    assert not th.allclose(before, th.nn.utils.parameters_to_vector(model.advantage_net.parameters()))
    model.save(tmp_path / "norml.zip")
    agent = PolicyGradient.from_meta(tmp_path / "norml.zip", test[0].make_env(), seed=0, device="cpu")
    for a, b in zip(model.advantage_net.parameters(), agent.learned_advantage.parameters()):
        assert th.equal(a, b)
    assert not agent.normalize_advantage
    with pytest.raises(ValueError, match="first_order"):
        NoRML("MlpPolicy", train, first_order=True)


def test_from_meta_refuses_a_model_whose_policy_was_not_meta_learned(tmp_path):
    from sb3_metashape.lirpg import LIRPGMeta

    train, test = CartPoles(max_episode_steps=50).split(6, 1, seed=0)
    LIRPGMeta("MlpPolicy", train, meta_batch_size=3, steps_per_task=20, seed=0).save(tmp_path / "lirpg.zip")
    with pytest.raises(ValueError, match="is not a saved NoRML or PolicyMAML"):
        PolicyGradient.from_meta(tmp_path / "lirpg.zip", test[0].make_env())


def test_a_loaded_model_goes_on_learning(tmp_path):
    train, _ = CartPoles(max_episode_steps=50).split(6, 1, seed=0)
    model = PolicyMAML("MlpPolicy", train, meta_batch_size=3, steps_per_task=20, seed=0, device="cpu").learn(60)
    model.save(tmp_path / "policy_maml.zip")
    loaded = PolicyMAML.load(tmp_path / "policy_maml.zip", device="cpu")
    loaded.learn(60, reset_num_timesteps=False)
    assert (loaded.num_timesteps, loaded._n_updates) == (120, 2)


@pytest.mark.parametrize("cls, total, counts", [(NoRML, 600, (600, 20)), (LIRPGMeta, 630, (660, 22))])
def test_an_interrupted_meta_training_resumes_to_the_model_an_uninterrupted_one_ends_with(tmp_path, monkeypatch, cls,
                                                                                          total, counts):
    # iterations of 3 tasks x 20 env steps; 630 is not a whole number of them (learn ends the 11th)
    config = merge(load_config("cartpoles", "smoke"), {"meta": {"total_timesteps": total}})
    ctx = get_domain("cartpoles").context(config, seed=0)
    train = TaskSet(ctx.distribution, [ctx.distribution.task(k) for k in range(4)], name="train")
    training = PolicyGradientMetaTraining(cls, checkpoint_iterations=3)
    set_random_seed(0)  # as the runner does at a job's start
    reference = training.model(ctx, train).learn(config["meta"]["total_timesteps"])

    save = PolicyGradientMetaTraining.save_checkpoint
    written: list[int] = []

    def save_then_stop(model, path):  # the machine goes away after the second checkpoint
        save(model, path)
        written.append(model.num_timesteps)
        if len(written) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(PolicyGradientMetaTraining, "save_checkpoint", staticmethod(save_then_stop))
    set_random_seed(0)
    with pytest.raises(KeyboardInterrupt):
        training(ctx, train, tmp_path)
    assert written == [180, 360] and (tmp_path / CHECKPOINT_FILE).is_file() and not (tmp_path / MODEL_FILE).exists()
    set_random_seed(7)  # a new process: other random states until the checkpoint's are restored
    trained = training(ctx, train, tmp_path)
    assert written == [180, 360, 540]  # the resumed run went on from 360
    assert (trained.env_steps, trained.updates) == (reference.num_timesteps, reference._n_updates) == counts
    assert not (tmp_path / CHECKPOINT_FILE).exists()
    resumed = cls.load(tmp_path / MODEL_FILE, device="cpu")
    for mine, theirs in ((resumed.policy, reference.policy), (getattr(resumed, cls.learned_module),
                                                               getattr(reference, cls.learned_module))):
        for name, value in theirs.state_dict().items():
            assert th.equal(mine.state_dict()[name], value), name


def test_a_job_resumes_only_its_own_checkpoint(tmp_path):
    """A checkpoint left by a job of other inputs (another config, the same folder) is not resumed: the runner
    removes it before the job starts, and the job meta-trains from the start."""
    from sb3_metashape.experiments.runner import execute_job, plan

    config = load_config("cartpoles", "smoke")
    jobs, _ = plan("cartpoles", "adaptation", config, [0], ["policy_maml"])
    job = next(job for job in jobs if job.kind == META_TRAIN)
    folder = job.folder(tmp_path)
    folder.mkdir(parents=True)
    (folder / ".key").write_text("the key of another config")
    (folder / CHECKPOINT_FILE).write_bytes(b"not a checkpoint of this job")
    result = execute_job(job, tmp_path)
    assert (result["env_steps"], result["updates"]) == (600, 20)
    assert (folder / ".key").read_text() == job.key and not (folder / CHECKPOINT_FILE).exists()


def test_a_corrupt_checkpoint_is_refused_with_its_path(tmp_path):
    config = load_config("cartpoles", "smoke")
    ctx = get_domain("cartpoles").context(config, seed=0)
    train = TaskSet(ctx.distribution, [ctx.distribution.task(k) for k in range(4)], name="train")
    (tmp_path / CHECKPOINT_FILE).write_bytes(b"half a checkpoint")
    with pytest.raises(ValueError, match=r"\.checkpoint\.pt is not a readable checkpoint of a PolicyMAML .*delete it"):
        PolicyGradientMetaTraining(PolicyMAML)(ctx, train, tmp_path)


def test_a_jobs_own_folder_keeps_its_checkpoint_and_loses_the_leftovers_of_a_killed_write(tmp_path):
    from sb3_metashape.experiments.runner import _claim

    (tmp_path / ".key").write_text("k")
    (tmp_path / CHECKPOINT_FILE).write_bytes(b"the job's own")
    (tmp_path / f".{CHECKPOINT_FILE}.0123.tmp").write_bytes(b"half written when the machine went away")
    _claim(tmp_path, "k")
    assert sorted(p.name for p in tmp_path.iterdir()) == [CHECKPOINT_FILE, ".key"]
