"""The methods registry (issue: value-based baselines): every method runs end to end where it applies."""

import numpy as np
import pytest

from sb3_metashape import Rainbow
from sb3_metashape.experiments.domains import CASES, DOMAIN_NAMES, get_domain
from sb3_metashape.experiments.evaluation import meta_test
from sb3_metashape.experiments.methods import METHODS
from sb3_metashape.shaping import ScaledPotential
from sb3_metashape.tasks import GridMazes

CONFIG = {
    "meta": dict(total_timesteps=400, meta_batch_size=4, steps_per_task=25, gradient_steps=2, batch_size=8,
                 buffer_size=500, target_update_interval=200),
    "test": dict(agent=dict(learning_starts=50, train_freq=4, gradient_steps=1, batch_size=16, buffer_size=2000,
                            target_update_interval=100),
                 total_gradient_steps=40, eval_interval=20, n_eval_episodes=1),
}
NAMES = ["ours", "no_shaping", "naive_averaging", "rainbow_naive_averaging", "mddqn", "vanilla_maml", "policy_maml",
         "norml", "lirpg_meta", "pearl", "ours_pearl", "mql", "ours_mql", "manhattan", "euclidean", "random_noise",
         "random_network", "oracle", "oracle_x0.25", "oracle_x0.5", "oracle_x2"]


def test_registry_holds_the_issue_names():
    assert sorted(METHODS) == sorted(NAMES)
    assert METHODS["vanilla_maml"].artifact_key == "ours"
    assert METHODS["vanilla_maml"].cases == ("adaptation",)
    assert not METHODS["manhattan"].applies_to("cartpoles", "shaping")
    assert METHODS["oracle"].applies_to("mazes", "shaping") and not METHODS["oracle"].applies_to("mazes", "adaptation")
    for method in METHODS.values():  # the names a method restricts itself to are domains and cases that exist
        assert set(method.domains or ()) <= set(DOMAIN_NAMES) and set(method.cases) <= set(CASES)


def test_the_scaled_oracles_are_c_v_star_on_mazes_only():
    """``oracle_x<c>`` shapes by ``c V*``: V*'s ranks at another scale, a shaping-only reference of the mazes."""
    from sb3_metashape.experiments.config import load_config

    ctx = get_domain("mazes").context(load_config("mazes", "smoke"), seed=0)
    task = ctx.distribution.task(3)
    cells, observations = GridMazes.free_cell_observations(task)
    values = GridMazes.optimal_values(task)[cells[:, 0], cells[:, 1]]
    for name, scale in (("oracle_x0.25", 0.25), ("oracle_x0.5", 0.5), ("oracle_x2", 2.0)):
        potential, gamma = METHODS[name].potential(ctx, None, task)
        assert isinstance(potential, ScaledPotential) and gamma == ctx.distribution.gamma
        np.testing.assert_allclose(potential(observations), scale * values)
        assert METHODS[name].cases == ("shaping",) and not METHODS[name].applies_to("minigrid", "shaping")


@pytest.mark.parametrize("domain_name", ["cartpoles", "mazes"])
def test_every_method_runs_end_to_end(domain_name, tmp_path):
    domain = get_domain(domain_name)
    ctx = domain.context(CONFIG, 0)
    train, test = ctx.distribution.split(6, 1, seed=0)
    folders, counts = {}, set()
    for method in METHODS.values():
        if method.meta_train is None or not (method.domains is None or domain_name in method.domains):
            continue
        folder = tmp_path / method.name
        folder.mkdir()
        trained = method.meta_train(ctx, train, folder)
        folders[method.name] = folder
        counts.add((trained.env_steps, trained.updates))
    assert counts == {(400, 8)}  # same env interactions and updates for every meta-training method
    meta_test_counts = set()
    for case in domain.cases:
        for method in METHODS.values():
            if not method.applies_to(domain_name, case):
                continue
            result = meta_test(method, ctx, case, test[0].index, folders.get(method.artifact_key))
            assert result["gradient_steps"] == [0, 20, 40], method.name
            assert all(np.isfinite(result["returns"]))
            meta_test_counts.add(result["updates"])
    assert meta_test_counts == {40}


def test_rainbow_prior_is_expected_value_at_the_greedy_action(tmp_path):
    import gymnasium as gym
    import torch as th

    model = Rainbow("MlpPolicy", gym.make("CartPole-v1"), seed=0, learning_starts=50).learn(100)
    obs = np.random.default_rng(0).normal(size=(5, 4)).astype(np.float32)
    with th.no_grad():
        probs = model.policy.q_net(th.as_tensor(obs), noise=False).exp()  # (n, actions, atoms), mean weights
        expected = (probs * model.q_net.support).sum(-1).max(-1).values.numpy()
    np.testing.assert_allclose(model.potential(obs), expected, rtol=1e-5, atol=1e-6)


def test_shaping_network_gives_the_stock_agent_its_own_network():
    """``test.shaping_network`` replaces the meta-trained architecture of the shaping case's stock agent (an MLP on
    the flattened maze frame instead of MazeCNN); the adaptation agents are not affected by it."""
    from stable_baselines3.common.torch_layers import FlattenExtractor

    from sb3_metashape.common.extractors import MazeCNN
    from sb3_metashape.experiments.config import load_config
    from sb3_metashape.experiments.evaluation import make_agent

    config = load_config("mazes", "smoke")
    ctx = get_domain("mazes").context(config, seed=0)
    task = ctx.distribution.split(config["split"]["n_train"], config["split"]["n_test"], seed=0)[1][0].index
    default = make_agent(METHODS["oracle"], ctx, "shaping", task, None)
    assert isinstance(default.q_net.features_extractor, MazeCNN)
    config["test"]["shaping_network"] = {"policy": "MlpPolicy", "policy_kwargs": {"net_arch": [48, 16]}}
    ctx = get_domain("mazes").context(config, seed=0)
    agent = make_agent(METHODS["oracle"], ctx, "shaping", task, None)
    assert isinstance(agent.q_net.features_extractor, FlattenExtractor)
    widths = [m.out_features for m in agent.q_net.q_net if hasattr(m, "out_features")]
    assert widths == [48, 16, 4]


def test_a_methods_own_agent_settings_reach_its_agent_only(tmp_path):
    """``test.method_agents.policy_maml.learning_rate`` is the step size of POLICY-BASED MAML's meta-test SGD steps;
    without it the meta-trained inner step size is; OURS' agent keeps the shared settings."""
    from sb3_metashape.experiments.config import merge
    from sb3_metashape.experiments.evaluation import make_agent

    ctx = get_domain("cartpoles").context(CONFIG, 0)
    train, test = ctx.distribution.split(6, 1, seed=0)
    for name in ("policy_maml", "ours"):
        (tmp_path / name).mkdir()
        METHODS[name].meta_train(ctx, train, tmp_path / name)
    inner = make_agent(METHODS["policy_maml"], ctx, "adaptation", test[0].index, tmp_path / "policy_maml")
    assert inner.learning_rate == 0.1  # PolicyMAML's inner_learning_rate
    own = merge(CONFIG, {"test": {"method_agents": {"policy_maml": {"learning_rate": 0.003}}}})
    ctx = get_domain("cartpoles").context(own, 0)
    agent = make_agent(METHODS["policy_maml"], ctx, "adaptation", test[0].index, tmp_path / "policy_maml")
    assert agent.learning_rate == 0.003 and agent.lr_schedule(1.0) == 0.003
    ours = make_agent(METHODS["ours"], ctx, "adaptation", test[0].index, tmp_path / "ours")
    assert ours.learning_rate == make_agent(METHODS["ours"], get_domain("cartpoles").context(CONFIG, 0),
                                            "adaptation", test[0].index, tmp_path / "ours").learning_rate != 0.003
