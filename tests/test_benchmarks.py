"""The sweep machinery of ``benchmarks/meta_overhead.py`` (its results file, its resume, its counts) and the summary of
``benchmarks/shaping_overhead.py``."""

from __future__ import annotations

import argparse
import csv
import importlib.util
import sys
from pathlib import Path

import pytest

_BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    """The script ``benchmarks/<name>.py`` as a module, registered while the tests of a module use it."""
    spec = importlib.util.spec_from_file_location(name, _BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


@pytest.fixture(scope="module")
def meta_overhead():
    yield from _load("meta_overhead")


def _result(meta_overhead, **changes):
    fields = dict(domain="mazes", steps_per_task=200, gradient_steps=1, meta_batch_size=10, env_steps=200_000,
                  first_order=False, meta_gradient="vmap", repeats=3, updates=100, env_steps_per_update=2000.0,
                  meta_seconds=19.96, naive_seconds=17.39, meta_update_ms=52.55, naive_update_ms=24.31,
                  ratio_median_of_pairs=1.147905, ratio_fastest_runs=1.147694, naive_update_share=0.14,
                  update_cost_ratio=2.16)
    return meta_overhead.Result(**{**fields, **changes})


def test_results_file_round_trip(meta_overhead, tmp_path):
    path = tmp_path / "sweep.csv"
    assert meta_overhead.read_results(path) == []
    rows = [_result(meta_overhead), _result(meta_overhead, domain="cartpoles", first_order=True, repeats=5)]
    for row in rows:
        meta_overhead.append_result(path, row)
    assert meta_overhead.read_results(path) == rows
    assert path.read_text().count("domain,") == 1  # one header
    assert rows[0].job() == meta_overhead.Job("mazes", 200, 1, 10, 200_000, False, "vmap", 3)


def test_an_empty_results_file_gets_its_header(meta_overhead, tmp_path):
    path = tmp_path / "sweep.csv"
    path.touch()
    assert meta_overhead.read_results(path) == []
    meta_overhead.append_result(path, _result(meta_overhead))
    assert meta_overhead.read_results(path) == [_result(meta_overhead)]


def test_garbled_results_file_is_refused(meta_overhead, tmp_path):
    path = tmp_path / "sweep.csv"
    meta_overhead.append_result(path, _result(meta_overhead))
    text = path.read_text()
    for garbled in (text.replace("mazes,200,1,", "mazes,two hundred,1,"),  # not a number
                    text.replace(",False,", ",no,"),  # a bool neither True nor False
                    text.rsplit(",", 3)[0] + "\n",  # a short row
                    "domain,steps_per_task\nmazes,200\n"):  # missing columns
        path.write_text(garbled)
        with pytest.raises(ValueError, match="sweep.csv is not a results file"):
            meta_overhead.read_results(path)


def test_summary_puts_the_settings_side_by_side(meta_overhead):
    """A row per domain, a column per setting; the target only at Algorithm 1's setting (50:1)."""
    assert meta_overhead.ALGORITHM_1_SETTING == (50, 1) and meta_overhead.DEFAULT_SETTING == (50, 10)
    rows = [_result(meta_overhead, domain="mazes", steps_per_task=50, gradient_steps=1, ratio_median_of_pairs=1.31,
                    ratio_fastest_runs=1.29),
            _result(meta_overhead, domain="mazes", steps_per_task=50, gradient_steps=10, ratio_median_of_pairs=2.2,
                    ratio_fastest_runs=2.25),
            _result(meta_overhead, domain="cartpoles", steps_per_task=50, gradient_steps=1,
                    ratio_median_of_pairs=1.02, ratio_fastest_runs=1.01)]
    table = meta_overhead.summary(rows, [(50, 1), (50, 10)]).splitlines()
    assert table[0] == ("| domain | 50:1 (Algorithm 1): median of pairs / fastest runs | 50:10 (package default): "
                        "median of pairs / fastest runs | target at Algorithm 1's setting (fastest runs) |")
    assert table[2] == "| cartpoles | 1.02x / 1.01x | - | <= 1.05x met |"
    assert table[3] == "| mazes | 1.31x / 1.29x | 2.20x / 2.25x | <= 1.2x missed |"
    assert "target" not in meta_overhead.summary(rows, [(50, 10)])


@pytest.mark.parametrize("text", ["50", "50:0", "a:b", "1:2:3"])
def test_bad_setting_is_refused(meta_overhead, text):
    with pytest.raises(argparse.ArgumentTypeError, match="setting"):
        meta_overhead._setting(text)


def test_sweep_counts_and_resume(meta_overhead, tmp_path, monkeypatch, capsys):
    path, figure = tmp_path / "sweep.csv", tmp_path / "sweep.png"

    def run(settings: list[str], *extra: str) -> list[dict[str, str]]:
        monkeypatch.setattr(sys, "argv", ["meta_overhead.py", "--domain", "cartpoles", "--settings", *settings,
                                          "--updates", "3", "--repeats", "1", "--meta-batch-size", "2", *extra,
                                          "--csv", str(path), "--plot", str(figure)])
        meta_overhead.main()
        return list(csv.DictReader(path.open()))

    [row] = run(["3:2"])
    # 3 updates at 2 per iteration: 2 iterations of 2 tasks x 3 steps
    assert (row["env_steps"], row["updates"], row["env_steps_per_update"]) == ("12", "4", "3.0")
    assert figure.stat().st_size > 10_000
    capsys.readouterr()
    rows = run(["3:2", "3:1"])  # a sweep interrupted after its first setting, resumed: only the second is measured
    assert capsys.readouterr().out.count("is in") == 1
    assert [(r["steps_per_task"], r["gradient_steps"], r["env_steps"]) for r in rows] == [("3", "2", "12"),
                                                                                          ("3", "1", "18")]
    rows = run(["3:2"], "--first-order")  # another job: measured
    assert len(rows) == 3 and rows[-1]["first_order"] == "True"


# --- benchmarks/shaping_overhead.py ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def shaping_overhead():
    yield from _load("shaping_overhead")


def test_shaping_overhead_summary_is_the_median_of_the_pairs(shaping_overhead):
    run = shaping_overhead.Run
    plain = [run(wall=2.0, cpu=1.0), run(wall=4.0, cpu=2.0), run(wall=1.0, cpu=1.0)]
    shaped = [run(wall=2.2, cpu=1.1, wrapper=0.05), run(wall=4.0, cpu=2.2, wrapper=0.4), run(wall=1.5, cpu=1.2,
                                                                                             wrapper=0.1)]
    summary = shaping_overhead.summarize(plain, shaped, steps=1000)
    assert summary.plain_us_per_step == pytest.approx(1000.0)  # median CPU of the plain runs / steps
    assert summary.wrapper_us_per_step == pytest.approx(100.0)
    assert summary.own_cpu_ratio == pytest.approx(1.1)  # median of 1.05, 1.2, 1.1
    assert summary.wall_ratio == pytest.approx(1.1)  # median of 1.1, 1.0, 1.5


def test_shaping_overhead_runs_and_prints_its_table(shaping_overhead, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["shaping_overhead.py", "--only", "mlp", "--reps", "1", "--mlp-steps", "150"])
    with pytest.raises(SystemExit) as exit_info:
        shaping_overhead.main()
    assert exit_info.value.code in (0, 1)  # 1: a target missed, which a run this short may well do
    [row] = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| mlp |")]
    assert row.startswith("| mlp | 150 | 1 | ") and "<= 1.10x" in row and " us | " in row


# --- benchmarks/prior_budget.py ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def prior_budget():
    yield from _load("prior_budget")


def test_prior_budget_saves_each_budget_and_resumes(prior_budget, tmp_path, monkeypatch):
    import json

    from sb3_metashape import Prior

    out, report = tmp_path / "out", tmp_path / "report"
    argv = ["prior_budget.py", "--methods", "ours", "--seeds", "0", "--budgets", "600,300", "--scale", "smoke",
            "--n-tasks", "2", "--out", str(out), "--report", str(report)]
    monkeypatch.setattr(sys, "argv", argv)
    prior_budget.main()
    saved = json.loads((out / "ours/seed0/budgets.json").read_text())
    assert [entry["budget"] for entry in saved] == [300, 600]  # sorted, each saved once its env steps are reached
    assert 0 < saved[0]["updates"] < saved[1]["updates"]
    assert Prior.load(out / "ours/seed0/prior_300.pt").metadata["num_timesteps"] >= 300
    record = json.loads((out / "results.json").read_text())
    assert [(row["method"], row["budget"]) for row in record["rows"]] == [("random_network", 0), ("ours", 300),
                                                                         ("ours", 600)]
    assert record["meta"]["total_timesteps"] == 600 and all(row["n_tasks"] == 2 for row in record["rows"])
    assert (report / "prior_budget.png").stat().st_size > 1000 and "| ours | 600 |" in (report / "README.md").read_text()
    monkeypatch.setattr(prior_budget, "meta_train", lambda *args: pytest.fail("a finished run was trained again"))
    prior_budget.main()
    assert json.loads((out / "results.json").read_text())["rows"] == record["rows"]


def test_prior_budget_workers_train_the_same_priors(tmp_path):
    """``--workers 2`` meta-trains in spawned processes: the same scores as one process, run by run."""
    import json
    import subprocess

    def rows(workers: int) -> list[dict]:
        out = tmp_path / f"workers{workers}"
        subprocess.run([sys.executable, str(_BENCHMARKS / "prior_budget.py"), "--methods", "ours", "naive_averaging",
                        "--seeds", "0", "--budgets", "300", "--scale", "smoke", "--n-tasks", "2", "--out", str(out),
                        "--workers", str(workers)], check=True, capture_output=True)
        return [{k: v for k, v in row.items() if k != "wall_s"}
                for row in json.loads((out / "results.json").read_text())["rows"]]

    pooled = rows(2)
    assert [row["method"] for row in pooled] == ["random_network", "ours", "naive_averaging"]
    assert pooled == rows(1)


# --- benchmarks/adaptation_dynamics.py ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def adaptation_dynamics():
    yield from _load("adaptation_dynamics")


def _variant_and_batch(cls):
    import gymnasium as gym
    import numpy as np

    model = cls("MlpPolicy", gym.make("CartPole-v1"), learning_starts=10_000, seed=0)
    model.learn(200)  # random data only
    np.random.seed(0)
    return model, model._sample_batch(32)


def _parameters(module):
    return [p.detach().clone() for p in module.parameters()]


def _changed(before, module):
    import torch as th

    return [not th.equal(b, p) for b, p in zip(before, module.parameters())]


def test_no_value_update_leaves_the_value_head_alone(adaptation_dynamics):
    model, batch = _variant_and_batch(adaptation_dynamics.NoValueUpdate)
    head, trunk = _parameters(model.q_net.value_head), _parameters(model.q_net.trunk)
    model.adaptation_step(batch)
    assert not any(_changed(head, model.q_net.value_head)) and all(_changed(trunk, model.q_net.trunk))


def test_two_optimizers_keep_separate_adam_moments(adaptation_dynamics):
    model, batch = _variant_and_batch(adaptation_dynamics.TwoOptimizers)
    model.adaptation_step(batch)
    first = model.policy.optimizer.state[next(model.q_net.trunk.parameters())]["exp_avg"]
    second = model.value_optimizer.state[next(model.q_net.trunk.parameters())]["exp_avg"]
    assert model.policy.optimizer is not model.value_optimizer and not first.equal(second)


def test_target_value_shaping_reads_the_target_network(adaptation_dynamics):
    import torch as th

    model, batch = _variant_and_batch(adaptation_dynamics.TargetValueShaping)
    with th.no_grad():
        for p in model.q_net.value_head.parameters():
            p.add_(1.0)  # online V moves, target V does not
    with th.no_grad():
        online = model.q_net.value(batch.observations), model.q_net.value(batch.next_observations)
        value, next_value = model.shaping_potentials(batch, *online)
        assert th.allclose(value, model.q_net_target.value(batch.observations))
        assert not th.allclose(value, model.q_net.value(batch.observations))


def test_probe_reads_the_heads_on_the_reference_states(adaptation_dynamics):
    import numpy as np
    import torch as th

    from sb3_metashape import AdaptiveShapingDQN
    from sb3_metashape.experiments.prior_quality import ReferenceValues

    model, batch = _variant_and_batch(AdaptiveShapingDQN)
    states = batch.observations.numpy()
    reference = ReferenceValues(0, states, np.arange(len(states), dtype=float), states[:3], np.ones(3))
    row = adaptation_dynamics.probe(model, reference)
    with th.no_grad():
        value, advantage = model.q_net.value_and_advantage(batch.observations)
    assert row["mean_value"] == pytest.approx(value.mean().item(), rel=1e-6)
    assert row["mean_max_advantage"] == pytest.approx(advantage.max(dim=-1).values.mean().item(), rel=1e-6)
    assert row["mae"] == pytest.approx(np.abs(value.numpy() - reference.values).mean(), rel=1e-5)


def test_each_variant_meta_tests_with_the_tuned_settings_of_the_method_it_varies(adaptation_dynamics):
    from sb3_metashape.experiments.config import load_config

    config = load_config("cartpoles", "paper")
    agents = config["test"]["method_agents"]
    assert agents["ours"] != agents["vanilla_maml"]
    assert adaptation_dynamics.own_settings(config, "vanilla_maml") == agents["vanilla_maml"]
    for variant in set(adaptation_dynamics.VARIANTS) - {"vanilla_maml"}:
        assert adaptation_dynamics.own_settings(config, variant) == agents["ours"]
    assert adaptation_dynamics.own_settings({"test": {}}, "alg2") == {}


def test_a_variant_meta_tests_from_the_runners_theta_end_to_end(adaptation_dynamics, tmp_path):
    """``run_job`` (what the benchmark's command runs per job) on a smoke meta-training of the runner: the runner's
    curve at every checkpoint, with a probe row at each evaluation (the first on theta), written to the variant's
    folder."""
    import json

    import torch as th

    from sb3_metashape import MetaDQN
    from sb3_metashape.experiments.config import load_config
    from sb3_metashape.experiments.domains import get_domain
    from sb3_metashape.experiments.methods import MODEL_FILE
    from sb3_metashape.experiments.prior_quality import reference_values
    from sb3_metashape.experiments.runner import META_TRAIN, execute_job, plan

    config = load_config("cartpoles", "smoke")
    jobs, splits = plan("cartpoles", "adaptation", config, [0], ["ours"], meta_out=tmp_path / "meta")
    execute_job(next(job for job in jobs if job.kind == META_TRAIN), tmp_path / "meta")
    task = splits[0].test[0]
    record = adaptation_dynamics.run_job("alg2", 0, task, "smoke", str(tmp_path / "meta"), str(tmp_path / "out"))
    steps = list(range(0, config["test"]["total_gradient_steps"] + 1, config["test"]["eval_interval"]))
    assert record["gradient_steps"] == steps and len(record["returns"]) == len(steps)
    assert len(record["probes"]) >= 2 and {"mean_value", "mae"} <= set(record["probes"][0])
    # the first probe reads theta itself, before any update
    theta = MetaDQN.load(tmp_path / "meta" / "seed0" / "meta" / "ours" / MODEL_FILE, device="cpu")
    [reference] = reference_values([get_domain("cartpoles").context(config, 0).distribution.task(task)], "cartpoles")
    with th.no_grad():
        theta_value = theta.q_net.value(th.as_tensor(reference.observations, dtype=th.float32)).mean().item()
    assert record["probes"][0]["gradient_steps"] == 0
    assert record["probes"][0]["mean_value"] == pytest.approx(theta_value, rel=1e-6)
    assert json.loads((tmp_path / "out" / "alg2" / f"seed0_task{task}.json").read_text()) == record


# --- benchmarks/cartpoles_shaping_ablation.py --------------------------------------------------------------------
@pytest.fixture(scope="module")
def shaping_ablation():
    yield from _load("cartpoles_shaping_ablation")


class _LinearPotential:
    gamma = 0.9

    def __call__(self, observations):
        return observations @ [1.0, 2.0, 3.0, 4.0] + 10.0


def test_next_potentials_match_gymnasium_steps(shaping_ablation):
    import copy

    import numpy as np

    task = shaping_ablation.distribution().task(7)
    env = task.make_env()
    env.reset(seed=0)
    states, expected = [], []
    for step in range(40):  # a random walk, far enough to fall: terminal next states count 0
        states.append(np.array(env.unwrapped.state, dtype=np.float64))
        row = []
        for action in (0, 1):
            probe = copy.deepcopy(env)
            observation, _, terminated, _, _ = probe.step(action)
            row.append(0.0 if terminated else 0.9 * _LinearPotential()(observation[None].astype(np.float64))[0])
        expected.append(row)
        _, _, terminated, truncated, _ = env.step(step % 3 == 0)
        if terminated or truncated:
            break
    got = shaping_ablation.next_potentials(_LinearPotential(), np.array(states), task.params["pole_length"])
    assert np.allclose(got, expected, atol=1e-4) and (np.array(expected) == 0).any()


def test_policy_probe_shares_of_a_one_action_policy(shaping_ablation):
    import gymnasium as gym
    import numpy as np
    import torch as th
    from stable_baselines3 import DQN

    from sb3_metashape.experiments.prior_quality import ReferenceValues, controller_actions

    states = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32) * 0.1
    reference = ReferenceValues(0, states, np.zeros(50), states[:0], np.zeros(0))
    potential_next = np.stack([np.zeros(50), np.arange(50) % 2], axis=1)  # action 1 is "myopic" on odd states
    model = DQN("MlpPolicy", gym.make("CartPole-v1"), learning_starts=10_000, seed=0)
    with th.no_grad():
        model.q_net.q_net[-1].bias.copy_(th.tensor([0.0, 1e3]))  # action 1 everywhere
    probe = shaping_ablation.PolicyProbe(gym.make("CartPole-v1"), reference, potential_next, every=1)
    probe.init_callback(model)
    row = probe.probe()
    assert row["one_action_share"] == 1.0
    assert row["myopic_share"] == pytest.approx(0.5)
    assert row["controller_agreement"] == pytest.approx(controller_actions(states).mean())


def test_target_network_y_regresses_on_the_target_network(adaptation_dynamics):
    import torch as th
    import torch.nn.functional as F

    model, batch = _variant_and_batch(adaptation_dynamics.TargetNetworkY)
    with th.no_grad():
        for p in model.q_net.advantage_head.parameters():
            p.add_(1.0)  # online A moves, target A does not
        value, advantage = model.q_net_target.value_and_advantage(batch.observations)
        expected = F.mse_loss(model.q_net.value(batch.observations), advantage.max(dim=-1).values + value)
    assert model.value_loss(batch).item() == pytest.approx(expected.item())
    online_value, online_advantage = model.q_net.value_and_advantage(batch.observations)
    online = F.mse_loss(online_value, (online_advantage.max(dim=-1).values + online_value).detach())
    assert model.value_loss(batch).item() != pytest.approx(online.item())


# --- benchmarks/onpolicy_budget.py -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def onpolicy_budget():
    yield from _load("onpolicy_budget")


def test_onpolicy_budget_saves_each_multiple_and_resumes(onpolicy_budget, tmp_path, monkeypatch):
    import json

    out, report = tmp_path / "out", tmp_path / "report"
    argv = ["onpolicy_budget.py", "--methods", "policy_maml", "--seeds", "0", "--multiples", "2,1", "--scale", "smoke",
            "--n-tasks", "1", "--out", str(out), "--report", str(report)]
    monkeypatch.setattr(sys, "argv", argv)
    onpolicy_budget.main()
    saved = json.loads((out / "meta/policy_maml/seed0/budgets.json").read_text())
    assert saved == [{"multiple": 1, "env_steps": 600, "updates": 20}, {"multiple": 2, "env_steps": 1200, "updates": 40}]
    assert (out / "meta/policy_maml/seed0/2x/model.zip").is_file()
    record = json.loads((out / "results.json").read_text())
    assert sorted((row["method"], row["case"], row["multiple"]) for row in record["rows"]) == [
        ("ours", "adaptation", 1), ("policy_maml", "adaptation", 1), ("policy_maml", "adaptation", 2)]
    assert len({(row["env_steps"], row["updates"]) for row in record["rows"]}) == 1  # the same meta-test counts
    assert all(row["start_return"] > 0 for row in record["rows"])
    assert (report / "onpolicy_budget.png").stat().st_size > 1000 and "| policy_maml | adaptation | 2x |" in (
        report / "README.md").read_text()
    monkeypatch.setattr(onpolicy_budget, "meta_train", lambda *args: pytest.fail("a finished run was trained again"))
    monkeypatch.setattr(onpolicy_budget, "meta_test_job", lambda *args: pytest.fail("a finished job ran again"))
    onpolicy_budget.main()
    assert json.loads((out / "results.json").read_text())["rows"] == record["rows"]

    monkeypatch.undo()  # a row of other meta-test settings (its key) is run again, and only that one
    monkeypatch.setattr(sys, "argv", argv)
    rows = sorted((out / "test").rglob("task*.json"))
    stale, kept = rows[0], {path: path.stat().st_mtime_ns for path in rows[1:]}
    stale.write_text(json.dumps({**json.loads(stale.read_text()), "key": "other settings"}))
    onpolicy_budget.main()
    assert json.loads(stale.read_text())["key"] != "other settings"
    assert {path: path.stat().st_mtime_ns for path in rows[1:]} == kept


# --- benchmarks/coinrun_speed.py ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def coinrun_speed():
    pytest.importorskip("procgen")
    yield from _load("coinrun_speed")


def test_coinrun_speed_job_shares_are_calls_times_counts(coinrun_speed):
    ms = {"env step": 0.5, "greedy action (NatureCNN)": 2.0, "potential V_theta(s)": 3.0, "DQN gradient step": 20.0,
          "meta-batch actions (MD3QN)": 10.0, "meta-update, OURS": 1000.0}
    config = {"distribution": {"max_episode_steps": 100},
              "test": {"total_gradient_steps": 1000, "eval_interval": 500, "n_eval_episodes": 2,
                       "agent": {"learning_starts": 500, "train_freq": 4, "gradient_steps": 1}},
              "meta": {"total_timesteps": 20000, "steps_per_task": 100, "meta_batch_size": 10, "gradient_steps": 10}}
    shares = coinrun_speed.job_shares(ms, config)
    test_job = shares["meta-test job (shaping)"]
    assert test_job["env steps (training)"] == pytest.approx(4500 * 0.5 / 1000)  # 500 + 1000 x 4 env steps
    assert test_job["potentials"] == pytest.approx(4500 * 3.0 / 1000)
    assert test_job["gradient steps"] == pytest.approx(1000 * 20.0 / 1000)
    assert test_job["evaluation (at most)"] == pytest.approx(3 * 2 * 100 * 2.5 / 1000)  # 3 checkpoints x 2 episodes
    meta_job = shares["meta-training job (OURS)"]
    assert meta_job["actions"] == pytest.approx(2000 * 10.0 / 1000)  # one batched call per meta-batch step
    assert meta_job["meta-updates"] == pytest.approx(200 * 1000.0 / 1000)  # 20 iterations x 10


def test_coinrun_speed_times_every_part_of_the_jobs(coinrun_speed, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["coinrun_speed.py", "--part", "jobs", "--scale", "smoke", "--calls", "1",
                                      "--repeats", "1"])
    coinrun_speed.main()
    out = capsys.readouterr().out
    for part in ("env step", "potential V_theta(s)", "Algorithm 2 gradient step", "meta-update, OURS",
                 "meta-training job (OURS)", "meta-updates"):
        assert part in out


@pytest.fixture(scope="module")
def maml_inner_step():
    yield from _load("maml_inner_step")


def test_the_gain_is_what_one_inner_step_does_to_a_q_offset(maml_inner_step):
    """Targets ``Q_theta + c`` on every row: eq. 8's step moves the batch's mean Q by ``gain * c`` (to first order)."""
    import numpy as np
    import torch as th
    from torch.func import functional_call

    from sb3_metashape.meta_dqn import MetaDQN
    from sb3_metashape.meta_dqn.maml import TDBatch, inner_step
    from sb3_metashape.tasks import CartPoles

    th.manual_seed(0)
    model = MetaDQN("MlpPolicy", CartPoles(max_episode_steps=50), inner_learning_rate=0.05, seed=0, device="cpu")
    obs = th.as_tensor(np.random.default_rng(0).normal(size=(32, 4)), dtype=th.float32)
    actions = th.as_tensor(np.arange(32) % 2)
    with th.no_grad():
        q = model.q_net(obs).gather(-1, actions[:, None]).squeeze(-1)
    offset = 1e-3
    batch = TDBatch(obs, actions, q + offset)
    phi, _ = inner_step(model.q_net, dict(model.q_net.named_parameters()), batch, model.inner_learning_rate)
    with th.no_grad():
        moved = functional_call(model.q_net, phi, (obs,)).gather(-1, actions[:, None]).squeeze(-1) - q
    measured = maml_inner_step.measure(model, (batch, batch))
    assert measured["gain"] > 0.01
    assert float(moved.mean()) / offset == pytest.approx(measured["gain"], rel=1e-2)
    assert measured["td_rms_theta"] == pytest.approx(offset, rel=1e-3)


# --- benchmarks/meta_train_cost.py -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def meta_train_cost():
    yield from _load("meta_train_cost")


def test_meta_train_cost_refuses_a_method_without_a_model_to_time(meta_train_cost):
    for method in ("no_shaping", "rainbow_naive_averaging"):
        with pytest.raises(ValueError, match=f"'{method}' has no meta-training model to time here"):
            meta_train_cost.measure("mazes", "smoke", method, warmup=60, steps=60)


def test_meta_train_cost_scales_the_measured_rate_to_the_config_total(meta_train_cost, monkeypatch, capsys):
    """The table's hours are the CPU seconds per 1000 env steps times the scale's ``meta.total_timesteps``."""
    rates = iter([2.0, 1.5, 4.0, 3.0])  # ours, naive_averaging, then the second repeat
    monkeypatch.setattr(meta_train_cost, "measure", lambda *args: next(rates))
    monkeypatch.setattr(sys, "argv", ["meta_train_cost.py", "--domain", "mazes", "--scale", "paper",
                                      "--methods", "ours", "naive_averaging"])
    meta_train_cost.main()
    rows = [line.split("|")[1:-1] for line in capsys.readouterr().out.splitlines() if line.startswith("| ")][1:]
    assert [[cell.strip() for cell in row] for row in rows] == [
        ["ours", "2.00", f"{2.0 * 500_000 / 1000 / 3600:.2f}"],        # the fastest of its two repeats
        ["naive_averaging", "1.50", f"{1.5 * 500_000 / 1000 / 3600:.2f}"]]


def test_meta_train_cost_times_a_real_meta_training(meta_train_cost):
    assert meta_train_cost.measure("mazes", "smoke", "ours", warmup=60, steps=60) > 0
