"""The reproduction pipeline (section 5) end to end at smoke scale: jobs, the counts check, resuming after an
interruption, the statistics, figures and report, the command line, and the Ray backend."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import Future
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.monitor import Monitor

from sb3_metashape.experiments import backends, evaluation as evaluation_module, runner, scheduler, stats, sweep
from sb3_metashape.experiments.cli import main, parse_seeds
from sb3_metashape.experiments.config import SCALES, ConfigError, config_path, load_config
from sb3_metashape.experiments.domains import DOMAIN_NAMES, get_domain
from sb3_metashape.experiments.report import method_label, render_report
from sb3_metashape.experiments.results import CountsMismatchError, ResultFileError
from sb3_metashape.common.machine import machine
from sb3_metashape.experiments.runner import META_TEST, META_TRAIN, PRIOR_QUALITY, plan
from sb3_metashape.experiments.scheduler import JobError
from sb3_metashape.experiments.stats import Curves, auc, describe_interval, ours_beats, summarize

def reproduce(out: Path, domain: str = "cartpoles", case: str = "shaping", **kwargs):
    kwargs.setdefault("seeds", [0])
    kwargs.setdefault("workers", 1)
    return sweep.reproduce(domain, case, "smoke", out=out, progress=False, **kwargs)


def result_files(out: Path) -> list[Path]:
    return sorted(p for p in out.glob("seed*/**/*.json"))


@pytest.fixture(scope="module")
def cartpoles(tmp_path_factory):
    """One uninterrupted CartPoles smoke sweep (shaping, seed 0, all methods): its folder and summary."""
    out = tmp_path_factory.mktemp("cartpoles")
    return out, reproduce(out)


# --- configs and the plan --------------------------------------------------------------------------------------
def test_the_domain_list_is_one():
    """The command line, the packaged configs and get_domain all read DOMAIN_NAMES."""
    from sb3_metashape.experiments.cli import build_parser

    assert DOMAIN_NAMES == ("cartpoles", "cartpoles-continuous", "mazes", "coinrun", "minigrid")
    assert {p.stem for p in config_path("cartpoles").parent.glob("*.yaml")} == set(DOMAIN_NAMES)
    domain_action = next(a for a in build_parser()._subparsers._group_actions[0].choices["reproduce"]._actions
                         if a.dest == "domain")
    assert tuple(domain_action.choices) == DOMAIN_NAMES
    own_packages = ("coinrun", "minigrid")  # procgen, minigrid
    assert [get_domain(name).name for name in DOMAIN_NAMES if name not in own_packages] == [
        name for name in DOMAIN_NAMES if name not in own_packages]
    with pytest.raises(ValueError, match="unknown domain 'atari'"):
        get_domain("atari")
    # only CoinRun needs procgen, and only MiniGrid minigrid
    code = "import sys, sb3_metashape.experiments.cli; print('procgen' in sys.modules, 'minigrid' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == \
        "False False"


def test_a_missing_experiments_package_is_named_with_the_extra(tmp_path):
    """Without a package of the experiments extra, the command says which and how to install it (no traceback)."""
    (tmp_path / "sitecustomize.py").write_text(
        "import importlib.util\nreal = importlib.util.find_spec\n"
        "importlib.util.find_spec = lambda name, *a: None if name == 'rliable' else real(name, *a)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run([sys.executable, "-m", "sb3_metashape", "reproduce", "--domain", "cartpoles", "--out",
                             str(tmp_path)], capture_output=True, text=True, env=env)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1] == (  # the last line: old gym's banner may come before it
        "sb3-metashape: error: the experiments need rliable, which is not installed: "
        "pip install 'sb3-metashape[experiments]'")


@pytest.mark.parametrize("domain", DOMAIN_NAMES)
def test_every_domain_has_every_scale(domain):
    for scale in SCALES:
        config = load_config(domain, scale)
        assert config["split"]["n_test"] >= 1 and config["test"]["total_gradient_steps"] % config["test"][
            "eval_interval"] == 0


def test_paper_scale_has_the_papers_numbers():
    def iterations(meta):
        return meta["total_timesteps"] // (meta["meta_batch_size"] * meta["steps_per_task"])

    # the paper's task counts and meta-iterations; CartPoles meta-tests 8 of its 40 tasks per seed, mazes 4 of its 40
    # maps (what their sweeps afford on this machine, docs/experiments.md)
    expected = {"cartpoles": (500, 8, 200), "mazes": (1000, 4, 1000), "coinrun": (2000, 1000, 1500)}
    for domain, (n_train, n_test, n_iterations) in expected.items():
        config = load_config(domain, "paper")
        assert (config["split"]["n_train"], config["split"]["n_test"]) == (n_train, n_test)
        assert iterations(config["meta"]) == n_iterations and config["meta"]["meta_batch_size"] == 10


def test_bad_config_is_refused(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("smoke:\n  split: {n_train: 2, n_test: 1}\n  typo: 1\n")
    with pytest.raises(ConfigError, match="unknown sections"):
        load_config("cartpoles", "smoke", path)
    with pytest.raises(ConfigError, match="unknown scale"):
        load_config("cartpoles", "huge")
    old_format = config_path("cartpoles-continuous").read_text().replace("agent:", "ddpg_agent:")
    path.write_text(old_format.replace("  test:\n", "  test:\n    agent: {}\n", 1))
    with pytest.raises(ConfigError, match=r"unknown keys \['ddpg_agent'\] in test"):
        load_config("cartpoles-continuous", "smoke", path)


def test_stock_agents_take_test_agent_and_only_dqn_the_md3qn_network():
    from stable_baselines3 import DDPG, DQN

    from sb3_metashape.experiments.domains import get_domain
    from sb3_metashape.experiments.evaluation import make_agent
    from sb3_metashape.experiments.methods import METHODS

    for name, cls in (("cartpoles-continuous", DDPG), ("cartpoles", DQN)):
        config = load_config(name, "smoke")
        ctx = get_domain(name).context(config, 0)
        agent = make_agent(METHODS["no_shaping"], ctx, "shaping", 0, None)
        assert type(agent) is cls and agent.gamma == ctx.distribution.gamma
        assert (agent.learning_starts, agent.batch_size) == (config["test"]["agent"]["learning_starts"],
                                                            config["test"]["agent"]["batch_size"])
        assert (agent.policy_kwargs.get("net_arch") == [32, 32]) == (cls is DQN)  # DDPG keeps its own networks
        if cls is DDPG:  # the config's float is the std of Gaussian exploration noise on the one action
            std = config["test"]["agent"]["action_noise"]
            assert std > 0 and np.array_equal(agent.action_noise._sigma, [std])
            assert np.array_equal(agent.action_noise._mu, [0.0])


def test_gaussian_action_noise_refuses_discrete_actions_and_a_negative_std():
    import gymnasium as gym

    from sb3_metashape.experiments.evaluation import gaussian_action_noise

    noise = gaussian_action_noise(gym.spaces.Box(-1, 1, (2,)), 0.3)
    samples = np.stack([noise() for _ in range(4000)])
    assert samples.shape == (4000, 2) and np.allclose(samples.std(axis=0), 0.3, rtol=0.1)
    with pytest.raises(ValueError, match="Box"):
        gaussian_action_noise(gym.spaces.Discrete(2), 0.1)
    with pytest.raises(ValueError, match=">= 0"):
        gaussian_action_noise(gym.spaces.Box(-1, 1, (1,)), -0.1)


def test_plan_shares_the_split_and_schedules_meta_training_first():
    config = load_config("cartpoles", "smoke")
    jobs, splits = plan("cartpoles", "adaptation", config, [0, 1], ["ours", "vanilla_maml", "naive_averaging"])
    kinds = [job.kind for job in jobs]
    order = [META_TRAIN, PRIOR_QUALITY, META_TEST]  # meta-training first, then the jobs that read it
    assert kinds == sorted(kinds, key=order.index)
    assert sorted(j.method for j in jobs if j.kind == META_TRAIN and j.seed == 0) == ["naive_averaging", "ours"]
    assert sorted(j.method for j in jobs if j.kind == PRIOR_QUALITY and j.seed == 0) == ["naive_averaging", "ours"]
    for job in jobs:
        split = splits[job.seed]
        if job.kind == META_TEST:
            assert job.task_index in split.test
            assert job.dependency.method == ("ours" if job.method == "vanilla_maml" else job.method)
        elif job.kind == PRIOR_QUALITY:  # every meta-learned potential, on its seed's test tasks
            assert job.test_indices == split.test and job.dependency.method == job.method
        else:
            assert job.train_indices == split.train
    assert not set(splits[0].train) & set(splits[0].test) and splits[0] != splits[1]
    with pytest.raises(ValueError, match="does not take part"):
        plan("cartpoles", "shaping", config, [0], ["vanilla_maml"])
    with pytest.raises(ValueError, match=r"named more than once: \['ours'\]"):
        plan("cartpoles", "shaping", config, [0], ["ours", "no_shaping", "ours"])


def test_command_line_arguments(tmp_path, capsys):
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("0,2,5-6") == [0, 2, 5, 6]
    with pytest.raises(Exception):
        parse_seeds("a-b")
    assert main(["reproduce", "--domain", "cartpoles", "--methods", "ours,manhattan", "--out", str(tmp_path)]) == 1
    assert "'manhattan' does not take part in cartpoles/shaping" in capsys.readouterr().err


# --- statistics --------------------------------------------------------------------------------------------------
def test_statistics_by_hand():
    steps = np.array([0, 10, 20])
    returns = np.array([[[0, 1, 2], [0, 3, 6]], [[1, 1, 1], [0, 0, 9]]], dtype=float)  # 2 seeds x 2 tasks
    curves = Curves(steps, returns, (0, 1), np.array([[0, 1], [2, 3]]))
    np.testing.assert_allclose(auc(curves), [[1.0, 3.0], [1.0, 2.25]])  # trapezoids / 20
    worse = Curves(steps, returns - 5, (0, 1), curves.task_indices)
    counts = {"meta_train": None, "meta_test": {"env_steps": [1, 1], "updates": [1, 1]}}
    config = {"stats": {"bootstrap_reps": 100}}
    summary = summarize({"ours": curves, "worse": worse}, {"ours": counts, "worse": counts}, config)
    ours = summary["methods"]["ours"]
    assert ours["curve"]["median"] == [0.0, 1.0, 4.0]
    assert ours["curve"]["q25"] == [0.0, 0.75, 1.75] and ours["curve"]["q75"] == [0.25, 1.5, 6.75]
    assert ours["final_return"]["median"] == 4.0 and ours["auc"]["median"] == 1.625
    improvement = summary["methods"]["worse"]["probability_of_improvement"]
    assert improvement["point"] == 1.0 and ours_beats(improvement)
    assert ours["probability_of_improvement"] is None


def _record(returns, shares=None):
    curve = {"gradient_steps": [0, 10, 20, 30][: len(returns)], "returns": returns}
    return {"curve": curve if shares is None else {**curve, "top_action_share": shares}}


def test_falls_to_a_one_action_policy_by_hand():
    records = [
        _record([10, 150, 190, 9], [0.5, 0.6, 0.55, 1.0]),    # falls at 30: one action, 9 <= 190 / 2
        _record([9, 9, 9, 9], [1.0, 1.0, 1.0, 1.0]),          # one action from the start: never did better
        _record([10, 150, 100, 80], [0.5, 0.6, 0.7, 1.0]),    # one action at 30, but 80 > 150 / 2
        _record([10, 150, 40, 190], [0.5, 0.5, 0.98, 0.5]),   # half the return at 20, but two actions
        _record([10, 150, 70, 9], [0.5, 0.5, 0.99, 1.0]),     # the first fall counts: 20
    ]
    assert stats.one_action_falls(records) == {"tasks": 2, "n_tasks": 5, "at": [20, 30], "median_step": 25.0}
    assert stats.one_action_falls([_record([10, 150, 190, 9])]) is None  # continuous actions: no shares


def test_the_greedy_policys_top_action_share_is_measured_on_its_evaluation_steps():
    class Always:  # what the callback reads of a model: a greedy policy and its counters
        _n_updates = num_timesteps = 0

        def __init__(self, rule):
            self.rule = rule

        def predict(self, observations, state=None, episode_start=None, deterministic=True):
            return np.array([self.rule(o) for o in observations]), None

    shares = []
    for rule in (lambda o: 0, lambda o: int(o[2] > 0)):  # one action; push the way the pole leans
        evaluation = evaluation_module.GradientStepEvaluation(Monitor(gym.make("CartPole-v1")), [0], 3)
        evaluation.model = Always(rule)
        evaluation._evaluate_due()
        shares.append(evaluation.top_action_share[0])
    assert shares[0] == 1.0 and 0.5 <= shares[1] < 0.9


def test_share_of_oracle_is_the_iqm_auc_over_oracles(cartpoles):
    """How close a method comes to the limit: IQM AUC over ORACLE's, the IQM by hand (the mean of the middle half of
    the 8 AUCs); a CI that holds it; in the report's table; absent without an ORACLE."""
    steps = np.array([0, 10])
    rng = np.random.default_rng(0)
    oracle_returns = rng.uniform(1, 2, size=(2, 4, 2))
    methods = {"ours": Curves(steps, 0.5 * oracle_returns, (0, 1), np.arange(8).reshape(2, 4)),
               "oracle": Curves(steps, oracle_returns, (0, 1), np.arange(8).reshape(2, 4)),
               "no_shaping": Curves(steps, rng.uniform(0, 1, size=(2, 4, 2)), (0, 1), np.arange(8).reshape(2, 4))}
    counts = {"meta_train": None, "meta_test": {"env_steps": [1, 1], "updates": [1, 1]}}
    summary = summarize(methods, dict.fromkeys(methods, counts), {"stats": {"bootstrap_reps": 200}})

    def iqm_by_hand(curves):
        return np.sort(auc(curves).reshape(-1))[2:6].mean()

    for name in ("ours", "no_shaping"):
        share = summary["methods"][name]["share_of_oracle_auc"]
        expected = iqm_by_hand(methods[name]) / iqm_by_hand(methods["oracle"])
        assert share["point"] == pytest.approx(expected, abs=1e-6) and share["ci_low"] <= expected <= share["ci_high"]
    ours = summary["methods"]["ours"]["share_of_oracle_auc"]
    assert ours["point"] == 0.5 and ours["ci_low"] < 0.5 < ours["ci_high"]  # half of ORACLE's on every task
    assert summary["methods"]["oracle"]["share_of_oracle_auc"] is None
    _, report_summary = cartpoles
    text = render_report({**report_summary, "methods": {**report_summary["methods"], **{
        name: {**report_summary["methods"]["ours"], **entry} for name, entry in summary["methods"].items()}}})
    assert f"| OURS | {describe_interval(ours)} |" in text.split("IQM AUC over ORACLE's")[1]
    del methods["oracle"]
    assert all(entry["share_of_oracle_auc"] is None for entry in summarize(
        methods, dict.fromkeys(methods, counts), {"stats": {"bootstrap_reps": 100}})["methods"].values())
    assert "over ORACLE's" not in render_report(report_summary)


def test_report_states_where_ours_does_not_beat_a_baseline(cartpoles):
    _, summary = cartpoles
    doctored = json.loads(json.dumps(summary))
    doctored["methods"]["no_shaping"]["probability_of_improvement"] = {"point": 0.2, "ci_low": 0.1, "ci_high": 0.3}
    doctored["methods"]["mddqn"]["probability_of_improvement"] = {"point": 0.9, "ci_low": 0.8, "ci_high": 0.95}
    text = render_report(doctored)
    assert "**NO SHAPING beats OURS**: P(OURS > NO SHAPING) = 0.20 [0.10, 0.30]" in text
    assert "OURS does not beat MDDQN" not in text and "| MDDQN |" in text


def test_bootstrap_intervals_do_not_depend_on_numpys_global_generator():
    """rliable draws its resamples from np.random's global state: the summary seeds it (and restores it), so the
    same results give the same intervals whatever ran before, in this process or another."""
    rng = np.random.default_rng(0)
    curves = Curves(np.array([0, 10]), rng.normal(size=(3, 6, 2)), (0, 1, 2), np.arange(18).reshape(3, 6))
    other = Curves(curves.gradient_steps, curves.returns + rng.normal(size=(3, 6, 2)), (0, 1, 2), curves.task_indices)
    counts = {"meta_train": None, "meta_test": {"env_steps": [1] * 3, "updates": [1] * 3}}
    config = {"stats": {"bootstrap_reps": 200}}
    summaries = []
    for seed in (1, 2):
        np.random.seed(seed)
        summaries.append(summarize({"ours": curves, "other": other}, {"ours": counts, "other": counts}, config))
        assert np.random.randint(1 << 30) == np.random.RandomState(seed).randint(1 << 30)  # the state is restored
    assert summaries[0]["methods"] == summaries[1]["methods"]
    assert summaries[0]["methods"]["ours"]["iqm_auc"]["ci_low"] < summaries[0]["methods"]["ours"]["iqm_auc"]["ci_high"]


# --- the pipeline end to end ---------------------------------------------------------------------------------------
def test_cartpoles_smoke_end_to_end(cartpoles):
    out, summary = cartpoles
    assert list(summary["methods"]) == sweep.default_methods("cartpoles", "shaping")
    assert (out / "REPORT.md").read_text().count("| ") > 5
    assert (out / "figures/figure3_cartpoles_shaping.png").stat().st_size > 1000
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["methods"] == summary["methods"]
    checkpoints = summary["gradient_steps"]
    for name, entry in summary["methods"].items():
        results = [json.loads(p.read_text()) for p in (out / "seed0/test/shaping" / name).glob("*.json")]
        returns = np.array([r["curve"]["returns"] for r in results])
        assert returns.shape == (load_config("cartpoles", "smoke")["split"]["n_test"], len(checkpoints))
        np.testing.assert_allclose(entry["curve"]["median"], np.median(returns, axis=0), atol=1e-6)
        np.testing.assert_allclose(entry["final_return"]["median"], np.median(returns[:, -1]), atol=1e-6)
        assert {r["updates"] for r in results} == {checkpoints[-1]}
        shares = np.array([r["curve"]["top_action_share"] for r in results])  # CartPole's 2 actions
        assert shares.shape == returns.shape and ((0.5 <= shares) & (shares <= 1.0)).all()
        assert entry["one_action_falls"] == stats.one_action_falls(results)
        assert all(r["config"]["split"] and r["package_version"] and r["wall_time_s"] >= 0 for r in results)
        assert entry["iqm_auc"]["ci_low"] <= entry["iqm_auc"]["point"] <= entry["iqm_auc"]["ci_high"]
    meta = [json.loads(p.read_text()) for p in out.glob("seed0/meta/*/result.json")]
    assert len({(r["env_steps"], r["updates"]) for r in meta}) == 1 and len(meta) == 5  # lirpg_meta meta-trains too
    quality = on_disk["prior_quality"]  # every meta-learned potential against the controller's returns
    assert quality["domain"] == "cartpoles"
    assert set(quality["methods"]) == {"ours", "naive_averaging", "mddqn", "rainbow_naive_averaging"}
    n_test = load_config("cartpoles", "smoke")["split"]["n_test"]
    for name, entry in quality["methods"].items():
        assert entry["summary"]["n_tasks"] == len(entry["tasks"]) == n_test
        assert entry["summary"]["mae"]["median"] > 0 and entry["summary"]["near_termination_reference"]["median"] == 1
        assert f"| {method_label(name)} | {n_test} | " in (out / "REPORT.md").read_text()


def test_rerun_skips_every_finished_job(cartpoles, monkeypatch):
    out, summary = cartpoles
    monkeypatch.setattr(backends, "execute_job", lambda *args: pytest.fail("a finished job ran again"))
    assert reproduce(out)["methods"] == summary["methods"]


def test_interrupted_sweep_resumes_to_the_same_summary(cartpoles, tmp_path, monkeypatch):
    calls = []
    real = runner.execute_job

    def crash_after_five(*args):
        calls.append(args[0].id)
        if len(calls) > 5:
            raise RuntimeError("simulated crash")
        return real(*args)

    monkeypatch.setattr(backends, "execute_job", crash_after_five)
    with pytest.raises(JobError, match="simulated crash"):
        reproduce(tmp_path)
    assert len(result_files(tmp_path)) == 5
    monkeypatch.setattr(backends, "execute_job", real)
    assert reproduce(tmp_path)["methods"] == cartpoles[1]["methods"]


def test_cancelling_a_pool_that_is_already_down_raises_nothing():
    """Ctrl-C reaches the workers too: the pool may be broken (or shut down) before the sweep cancels it."""
    backend = backends.LocalPoolBackend(2)
    assert backend.submit(_FakeJob("x"), Path("unused")).exception() is not None  # a job that fails in a worker
    backend.pool.shutdown()
    backend.shutdown(cancel=True)


class _FakeJob:
    """What the scheduler reads of a job: its id, its dependency, where its result is and how to load it."""

    def __init__(self, job_id, dependency=None):
        self.id, self.dependency = job_id, dependency

    def result_path(self, out):
        return out / self.id

    def load(self, out):
        return {"job": self.id, "loaded": True}

    def has_artifacts(self, out, record):
        return True

    def reads(self, record, dependency_record):
        return True


class _InlineBackend:
    """Runs each job at submission, one slot, and records the order; ``fail`` names jobs that raise."""

    slots = 1

    def __init__(self, fail=()):
        self.started, self.fail = [], set(fail)

    def submit(self, job, out):
        self.started.append(job.id)
        future = Future()
        if job.id in self.fail:
            future.set_exception(RuntimeError(f"{job.id} broke"))
        else:
            future.set_result({"job": job.id})
        return future

    def shutdown(self, cancel=False):
        pass


def _two_seeds():
    train = [_FakeJob("train0"), _FakeJob("train1")]
    return [*train, *(_FakeJob(f"test{s}-{k}", train[s]) for s in (0, 1) for k in range(2))]


def test_scheduler_starts_jobs_in_priority_order_once_their_training_is_done(tmp_path):
    backend = _InlineBackend()
    results = scheduler.run_jobs(_two_seeds(), tmp_path, backend, progress=False)
    assert backend.started == ["train0", "train1", "test0-0", "test0-1", "test1-0", "test1-1"]
    assert sorted(results) == sorted(backend.started)


def test_scheduler_starts_nothing_after_a_failure_and_no_test_of_a_failed_training(tmp_path):
    backend = _InlineBackend(fail={"train0"})
    with pytest.raises(JobError, match="train0 broke"):
        scheduler.run_jobs(_two_seeds(), tmp_path, backend, progress=False)
    assert backend.started == ["train0"]


def test_scheduler_resumes_with_the_tests_of_a_finished_training(tmp_path):
    (tmp_path / "train0").write_text("{}")  # train0's result is on disk: its tests can start at once
    backend = _InlineBackend()
    results = scheduler.run_jobs(_two_seeds(), tmp_path, backend, progress=False)
    assert backend.started == ["train1", "test0-0", "test0-1", "test1-0", "test1-1"]
    assert results["train0"]["loaded"]


def test_scheduler_refuses_tests_whose_training_is_not_in_the_sweep_before_running_anything(tmp_path):
    backend = _InlineBackend()
    with pytest.raises(RuntimeError, match="not part of the sweep: test0"):
        scheduler.run_jobs([_FakeJob("train1"), _FakeJob("test0", _FakeJob("elsewhere"))], tmp_path, backend,
                        progress=False)
    assert backend.started == []


def test_scheduler_refuses_jobs_that_can_never_start(tmp_path):
    first, second = _FakeJob("a"), _FakeJob("b")
    first.dependency, second.dependency = second, first
    with pytest.raises(RuntimeError, match="can never start"):
        scheduler.run_jobs([first, second], tmp_path, _InlineBackend(), progress=False)


def test_scheduler_is_linear_in_the_number_of_jobs(tmp_path):
    """The paper's CoinRun sweep has tens of thousands of meta-test jobs: scheduling them takes no noticeable time."""
    train = [_FakeJob(f"train{s}") for s in range(5)]
    jobs = [*train, *(_FakeJob(f"test{s}-{k}", train[s]) for s in range(5) for k in range(8000))]
    start = time.perf_counter()
    scheduler.run_jobs(jobs, tmp_path, _InlineBackend(), progress=False)
    assert time.perf_counter() - start < 10.0  # a rescan of the pending jobs per start took 45 s here


def test_sigkilled_command_resumes_to_the_same_summary(cartpoles, tmp_path):
    """The console command with a process pool, killed (SIGKILL, workers included) midway, then run again."""
    command = [sys.executable, "-m", "sb3_metashape", "reproduce", "--domain", "cartpoles", "--case", "shaping",
               "--scale", "smoke", "--seeds", "0", "--workers", "2", "--no-progress", "--out", str(tmp_path)]
    process = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while len(result_files(tmp_path)) < 3 and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGKILL)  # the command and its pool's workers
    process.wait()
    finished = len(result_files(tmp_path))
    assert 3 <= finished < 14, process.stderr.read().decode()[-2000:]
    assert main(["reproduce", "--domain", "cartpoles", "--scale", "smoke", "--seeds", "0", "--workers", "1",
                 "--no-progress", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["methods"] == cartpoles[1]["methods"]


def _session_alive(session: int) -> bool:
    try:
        os.killpg(session, 0)
    except ProcessLookupError:
        return False
    return True


def test_sigterm_stops_the_command_and_its_workers(tmp_path):
    """SIGTERM to the command alone (what ``timeout`` and ``kill`` send) stops its pool's workers too, and keeps the
    finished jobs' records."""
    command = [sys.executable, "-m", "sb3_metashape", "reproduce", "--domain", "cartpoles", "--case", "shaping",
               "--scale", "smoke", "--seeds", "0", "--workers", "2", "--no-progress", "--out", str(tmp_path)]
    process = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while len(result_files(tmp_path)) < 2 and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert process.poll() is None, process.stderr.read().decode()[-2000:]
        process.terminate()
        assert process.wait(timeout=60) == 130
        assert "stopped; every finished job is recorded" in process.stderr.read().decode()
        deadline = time.monotonic() + 30
        while _session_alive(process.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _session_alive(process.pid), "the pool's workers outlived the command"
        assert len(result_files(tmp_path)) >= 2
    finally:
        if _session_alive(process.pid):
            os.killpg(process.pid, signal.SIGKILL)


def test_a_doctored_count_fails_the_check(cartpoles, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(cartpoles[0], out)
    path = out / "seed0/test/shaping/mddqn" / sorted(p.name for p in (out / "seed0/test/shaping/mddqn").iterdir())[0]
    result = json.loads(path.read_text())
    result["env_steps"] += 4
    path.write_text(json.dumps(result))
    with pytest.raises(CountsMismatchError, match=f"(?s)meta-testing.*mddqn: {result['env_steps']} env steps"):
        reproduce(out)
    result["env_steps"] -= 4
    path.write_text(json.dumps(result))
    meta = out / "seed0/meta/naive_averaging/result.json"
    result = json.loads(meta.read_text())
    result["updates"] -= 1
    meta.write_text(json.dumps(result))
    with pytest.raises(CountsMismatchError, match=f"(?s)meta-training.*naive_averaging: .*, {result['updates']} upd"):
        reproduce(out)


def test_corrupt_or_stale_results_are_refused_by_name(cartpoles, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(cartpoles[0], out)
    path = out / "seed0/meta/ours/result.json"
    path.write_text(path.read_text()[:50])
    with pytest.raises(ResultFileError, match=str(path)):
        reproduce(out)
    shutil.copy(cartpoles[0] / "seed0/meta/ours/result.json", path)
    (out / "seed0/meta/mddqn/prior.pt").write_bytes(b"not a prior")
    with pytest.raises(ResultFileError, match="prior.pt changed"):
        reproduce(out)
    shutil.copy(cartpoles[0] / "seed0/meta/mddqn/prior.pt", out / "seed0/meta/mddqn/prior.pt")
    config = tmp_path / "other.yaml"
    config.write_text(config_path("cartpoles").read_text().replace(
        "total_gradient_steps: 60", "total_gradient_steps: 40"))
    with pytest.raises(ResultFileError, match="other inputs"):
        reproduce(out, config_file=config)
    with pytest.raises(sweep.SweepFolderError, match="cartpoles/shaping"):
        reproduce(out, case="adaptation")


def _section(report: Path, heading: str) -> list[str]:
    """The lines of ``report``'s section whose heading starts with ``heading``, up to the next heading."""
    lines = report.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(heading)) + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("#")), len(lines))
    return [line for line in lines[start:end] if line]


@pytest.mark.parametrize("domain, case", [("cartpoles", "adaptation"), ("cartpoles-continuous", "shaping"),
                                          ("mazes", "shaping"), ("mazes", "adaptation")])
def test_smoke_sweep(domain, case, tmp_path):
    summary = reproduce(tmp_path, domain, case)
    assert list(summary["methods"]) == sweep.default_methods(domain, case)
    for path in summary["figures"]:
        assert (tmp_path / path).stat().st_size > 1000
    if domain == "mazes":
        assert "figure2" in summary and -1.0 <= summary["figure2"]["median"] <= 1.0
        quality = summary["prior_quality"]["methods"]  # Figure 2's Spearman is OURS' prior quality
        assert set(quality) == {"ours", "naive_averaging", "mddqn", "rainbow_naive_averaging"}
        assert summary["figure2"]["median"] == quality["ours"]["summary"]["spearman"]["median"]
        assert "## Prior quality" in (tmp_path / "REPORT.md").read_text()
        assert {"oracle", "manhattan", "random_network"} <= set(summary["methods"]) or case == "adaptation"
    if domain == "cartpoles-continuous":
        assert "figures/figure4b_cartpoles_continuous_ddpg.png" in summary["figures"]
        assert all(entry["one_action_falls"] is None for entry in summary["methods"].values())  # no discrete actions
    if (domain, case) == ("mazes", "shaping"):
        assert "figures/figure4a_mazes_hand_designed.png" in summary["figures"]
        assert "figures/oracle_scale_mazes.png" in summary["figures"]
        scale_rows = _section(tmp_path / "REPORT.md", "## What a potential's scale costs")[3:]
        scales = [float(row.split(" | ")[1]) for row in scale_rows]  # c = 0.25, 0.5, 1, 2, then the priors' own
        assert scales[:4] == [0.25, 0.5, 1.0, 2.0] and len(scales) == 4 + len(quality)
    if case == "adaptation":  # the default methods include PEARL and MQL, with and without OURS
        assert f"figures/figure4c_{domain}_context.png" in summary["figures"]


def test_a_task_distribution_of_the_factory_runs_the_protocol(tmp_path):
    """MiniGrid (a TaskDistribution) through the runner: meta-training, shaping by the prior and by the oracle, its
    gates, and its curves as the share of layouts solved (``stats.solved_return: 1``) at each checkpoint."""
    pytest.importorskip("minigrid")
    summary = reproduce(tmp_path, "minigrid", "shaping", methods=["no_shaping", "ours", "oracle"])
    assert set(summary["methods"]) == {"no_shaping", "ours", "oracle"}
    assert [gate["name"] for gate in summary["gates"]] == ["oracle_beats_no_shaping", "oracle_solves"]
    assert summary["aggregation"] == "solve_ratio"
    for name, entry in summary["methods"].items():
        returns = np.array([json.loads(f.read_text())["curve"]["returns"]
                            for f in tmp_path.glob(f"seed0/test/shaping/{name}/task*.json")])
        np.testing.assert_allclose(entry["solve_ratio"]["mean"], (returns >= 1.0).mean(axis=0))  # one seed: std 0
        assert entry["solve_ratio"]["std"] == [0.0] * returns.shape[1]
    assert len(list(tmp_path.glob("seed0/test/shaping/oracle/task*.json"))) == load_config("minigrid", "smoke")[
        "split"]["n_test"]
    assert (tmp_path / "seed0/meta/ours/prior.pt").is_file()


def test_ray_backend_gives_the_local_results(cartpoles, tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        summary = reproduce(tmp_path, methods=["ours", "no_shaping"], workers=None, backend="ray")
    finally:
        ray.shutdown()
    for name in ("ours", "no_shaping"):
        assert summary["methods"][name]["curve"] == cartpoles[1]["methods"][name]["curve"]


def test_a_config_that_repeats_a_key_is_refused(tmp_path):
    """YAML keeps the last of two equal keys; the loader refuses the file instead (a second `gates:` would win)."""
    path = tmp_path / "cartpoles.yaml"
    path.write_text(config_path("cartpoles").read_text() + "  stats: {bootstrap_reps: 10}\n")
    with pytest.raises(ConfigError, match=r"repeated keys \['stats'\]"):
        load_config("cartpoles", "paper", path)


def test_both_cases_and_continuous_cartpoles_share_one_meta_training_in_meta_out(tmp_path, monkeypatch):
    """With the same ``meta_out``, the adaptation sweep and the continuous CartPoles sweep meta-test from the shaping
    sweep's meta-training: no meta-train job runs again, and the sweep folders hold meta-test results only."""
    meta = tmp_path / "meta"
    shaping = reproduce(tmp_path / "shaping", methods=["ours", "no_shaping"], meta_out=meta)
    trained = (meta / "seed0" / "meta" / "ours" / "result.json").read_bytes()
    executed = []
    real = runner.execute_job
    monkeypatch.setattr(backends, "execute_job", lambda job, *args: executed.append(job.kind) or real(job, *args))
    adaptation = reproduce(tmp_path / "adaptation", case="adaptation", methods=["ours", "vanilla_maml"],
                           meta_out=meta)
    continuous = reproduce(tmp_path / "continuous", domain="cartpoles-continuous", methods=["ours", "no_shaping"],
                           meta_out=meta)
    assert executed and set(executed) == {META_TEST}
    assert (meta / "seed0" / "meta" / "ours" / "result.json").read_bytes() == trained
    assert not [path for sweep_folder in ("shaping", "adaptation", "continuous")
                for path in tmp_path.glob(f"{sweep_folder}/seed0/meta")]
    for summary in (adaptation, continuous):
        assert summary["methods"]["ours"]["counts"]["meta_train"] == shaping["methods"]["ours"]["counts"]["meta_train"]
    executed.clear()  # a DDPG job's record has the key it was planned with (SB3 writes into the policy_kwargs it gets)
    assert reproduce(tmp_path / "continuous", domain="cartpoles-continuous", methods=["ours", "no_shaping"],
                     meta_out=meta)["methods"] == continuous["methods"] and not executed
    assert json.loads((tmp_path / "adaptation" / "run.json").read_text())["meta_out"] == str(meta)


def test_continuous_cartpoles_meta_trains_as_the_discrete_at_every_scale():
    """The continuous sweep's meta-train jobs are the discrete CartPoles sweep's (the same ids and keys), so the
    two configs' meta-training settings stay the same at each scale."""
    for scale in ("smoke", "small", "paper"):
        jobs = {}
        for domain in ("cartpoles", "cartpoles-continuous"):
            planned, _ = plan(domain, "shaping", load_config(domain, scale), [0, 1],
                              sweep.default_methods("cartpoles-continuous", "shaping"))
            jobs[domain] = {job.id: job.key for job in planned if job.kind == META_TRAIN}
        assert jobs["cartpoles"] and jobs["cartpoles"] == jobs["cartpoles-continuous"], scale


# --- a sweep in shards over sessions that do not share a disk ---------------------------------------------------
SHARD_METHODS = ["ours", "no_shaping"]


def _artifacts(*folders):
    return sorted(p for folder in folders for name in ("model.zip", "prior.pt") for p in folder.rglob(name))


def _comparable(summary):
    """A summary less what differs between two runs of the same jobs: wall times and where the folders are."""
    return {key: value for key, value in summary.items() if key not in ("wall_time_s", "run", "rebuilds")}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """Seeds 0 and 1 of a CartPoles smoke sweep in one call, its meta-training beside it as the docs lay it out."""
    out = tmp_path_factory.mktemp("uninterrupted")
    return reproduce(out / "shaping", seeds=[0, 1], methods=SHARD_METHODS, meta_out=out / "meta")


@pytest.fixture
def sharded(tmp_path, monkeypatch):
    """The same sweep as two shards, seed 0 then seed 1, every model and prior file deleted after each, as a new
    session's clone would lack them; yields the two folders and a list of the jobs each later call executes."""
    records, meta = tmp_path / "shaping", tmp_path / "meta"
    for seed in (0, 1):
        reproduce(records, seeds=[seed], methods=SHARD_METHODS, meta_out=meta)
        for path in _artifacts(records, meta):
            path.unlink()
    executed = []
    real = runner.execute_job
    monkeypatch.setattr(backends, "execute_job", lambda job, *args: executed.append(job.id) or real(job, *args))
    yield records, meta, executed


def test_shards_with_their_artifacts_gone_run_no_job_again_and_sum_up_to_one_run(uninterrupted, sharded):
    records, meta, executed = sharded
    summary = reproduce(records, seeds=[0, 1], meta_out=meta)  # the folder's methods
    assert executed == [] and not _artifacts(records, meta)
    assert _comparable(summary) == _comparable(uninterrupted)
    assert summary["coverage"] == {"seeds": [0, 1], "protocol_seeds": [0, 1, 2, 3, 4], "complete": False,
                                   "incomplete": {}}
    assert (records / "REPORT.md").read_text().startswith(
        "**Partial sweep**: seeds 0-1 of the protocol's 0-4 are in")
    with pytest.raises(sweep.SweepFolderError, match=r"leaves out \['no_shaping'\]"):
        reproduce(records, seeds=[0], methods=["ours"], meta_out=meta)


def test_a_method_added_to_a_sharded_sweep_leaves_the_seeds_without_its_jobs_out_until_they_run(sharded):
    records, meta, executed = sharded
    added = [*SHARD_METHODS, "naive_averaging"]
    summary = reproduce(records, seeds=[1], methods=added, meta_out=meta)
    assert executed and all("naive_averaging" in job_id and "seed1" in job_id for job_id in executed)
    assert summary["run"]["methods"] == added and summary["coverage"]["seeds"] == [1]
    seed0 = summary["coverage"]["incomplete"][0]
    assert seed0 == {"recorded": 6, "jobs": 6 + len(executed)}  # its ours and no_shaping jobs, none of the added
    assert json.loads((records / "run.json").read_text())["methods"] == added
    executed.clear()
    summary = reproduce(records, seeds=[0], meta_out=meta)  # the folder's methods, now with the added one
    assert executed and all("naive_averaging" in job_id and "seed0" in job_id for job_id in executed)
    assert summary["coverage"]["seeds"] == [0, 1] and summary["coverage"]["incomplete"] == {}


def test_a_shard_whose_records_are_deleted_runs_again_on_its_own(uninterrupted, sharded):
    records, meta, executed = sharded
    for path in [*records.glob("seed1/**/*.json"), *meta.glob("seed1/**/*.json")]:
        path.unlink()
    partial = json.loads((records / "run.json").read_text())
    assert reproduce(records, seeds=[0], meta_out=meta)["coverage"]["incomplete"] == {1: {"recorded": 0, "jobs": 6}}
    assert executed == [] and partial["seeds"] == [0, 1]
    summary = reproduce(records, seeds=[1], meta_out=meta)
    assert executed and all(job_id.startswith("seed1/") for job_id in executed)
    assert len(executed) == 1 + 1 + 2 * 2  # OURS' meta-training and its prior quality, 2 methods x 2 tasks
    assert _comparable(summary) == _comparable(uninterrupted)


def _doctor_weights(meta, records, artifact):
    """Give OURS' seed-0 meta-train record, and the records of the jobs that read it, another digest of ``artifact``
    (as a rebuild on another CPU, or with another prior file format, would see them); return the readers."""
    readers = [*records.glob("seed0/test/shaping/ours/*.json"), meta / "seed0/prior_quality/ours.json"]
    for path in [meta / "seed0/meta/ours/result.json", *readers]:
        record = json.loads(path.read_text())
        weights = record["weights" if path.name == "result.json" else "meta_train_weights"]
        weights[artifact] = "0" * 64
        path.write_text(json.dumps(record))
    return readers


@pytest.mark.parametrize("doctored", [None, "prior.pt"])
def test_a_rebuilt_meta_training_that_matches_its_record_keeps_the_jobs_recorded_from_it(uninterrupted, sharded,
                                                                                         doctored):
    """The same model, and with ``prior.pt`` another prior file (a file format of another version): the same
    weights."""
    records, meta, executed = sharded
    if doctored is not None:
        _doctor_weights(meta, records, doctored)
    pending = sorted(records.glob("seed0/test/shaping/ours/*.json"))[0]
    pending.unlink()  # a job that needs OURS' artifacts of seed 0, which are gone
    summary = reproduce(records, seeds=[0], meta_out=meta)
    assert executed == ["seed0/meta/ours", f"seed0/test/shaping/ours/{pending.stem}"]
    assert [entry["rebuilds"][0]["weights_matched"] for entry in summary["rebuilds"]] == [True]
    assert "weights matched that record" in (records / "REPORT.md").read_text()
    assert _comparable(summary) == _comparable(uninterrupted)


def test_a_rebuilt_meta_training_that_differs_from_its_record_runs_every_job_that_read_it_again(uninterrupted,
                                                                                                sharded):
    """As on another CPU: the record names other weights (here: doctored, with the jobs recorded from them)."""
    records, meta, executed = sharded
    readers = _doctor_weights(meta, records, "model.zip")
    pending = readers.pop(0)
    pending.unlink()
    summary = reproduce(records, seeds=[0], meta_out=meta)
    assert executed[0] == "seed0/meta/ours"
    assert sorted(executed[1:]) == sorted(["seed0/prior_quality/ours", *(f"seed0/test/shaping/ours/{p.stem}"
                                                                         for p in [pending, *readers[:-1]])])
    assert [entry["rebuilds"][0]["weights_matched"] for entry in summary["rebuilds"]] == [False]
    assert "the seed uses one prior" in (records / "REPORT.md").read_text()
    rebuild = summary["rebuilds"][0]
    assert rebuild["rebuilds"][0]["weights"]["model.zip"] == "0" * 64  # the weights it replaced, as recorded
    assert rebuild["machine"] == rebuild["rebuilds"][0]["machine"] == machine()  # both builds ran here
    assert f"({machine()['cpu']}, {machine()['cpu_capability']}, torch {torch.__version__})" in \
        (records / "REPORT.md").read_text()
    assert _comparable(summary) == _comparable(uninterrupted)


def test_a_meta_training_whose_artifacts_changed_is_refused_and_runs_again_once_they_are_moved_aside(sharded):
    """Artifacts on disk that are not the recorded ones (another machine's build): refused, and the error says how to
    rebuild with the record kept; moving them aside rebuilds the job and compares the weights with the record."""
    records, meta, executed = sharded
    pending = sorted(records.glob("seed0/test/shaping/ours/*.json"))
    pending[0].unlink()
    reproduce(records, seeds=[0], meta_out=meta)  # rebuilds OURS' seed 0: its artifacts are on disk again
    folder = meta / "seed0" / "meta" / "ours"
    with open(folder / "prior.pt", "ab") as file:
        file.write(b"\0")
    pending[1].unlink()
    with pytest.raises(ResultFileError, match="changed since the job wrote it.*move the artifacts of"):
        reproduce(records, seeds=[0], meta_out=meta)
    for path in _artifacts(folder):
        path.unlink()
    executed.clear()
    summary = reproduce(records, seeds=[0], meta_out=meta)
    assert executed == ["seed0/meta/ours", f"seed0/test/shaping/ours/{pending[1].stem}"]
    assert [rebuild["weights_matched"] for rebuild in summary["rebuilds"][0]["rebuilds"]] == [True, True]
