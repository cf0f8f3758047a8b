"""Tuning the shared meta-test agent (``sb3-metashape tune``): the grid, the tasks it may use, the job ids, the
selection, and a smoke run that resumes."""

import json

import pytest
import yaml

from sb3_metashape.experiments import backends, runner, sweep, tuning
from sb3_metashape.experiments.cli import main
from sb3_metashape.experiments.config import ConfigError, config_path, load_config, merge
from sb3_metashape.experiments.domains import get_domain
from sb3_metashape.experiments.evaluation import make_agent
from sb3_metashape.experiments.methods import get_method
from sb3_metashape.experiments.runner import META_TEST, META_TRAIN, plan


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """One cartpoles smoke tuning (4 candidates x 2 tasks, in this process): its folder and record."""
    out = tmp_path_factory.mktemp("tune")
    return out, tuning.tune("cartpoles", "smoke", out, workers=1, progress=False)


def test_the_grid_expands_to_its_exact_product():
    grid = {"learning_rate": [1e-3, 5e-4], "train_freq+gradient_steps": [[4, 1], [1, 2]], "batch_size": [32]}
    assert tuning.expand_grid(grid) == [
        {"learning_rate": 1e-3, "train_freq": 4, "gradient_steps": 1, "batch_size": 32},
        {"learning_rate": 1e-3, "train_freq": 1, "gradient_steps": 2, "batch_size": 32},
        {"learning_rate": 5e-4, "train_freq": 4, "gradient_steps": 1, "batch_size": 32},
        {"learning_rate": 5e-4, "train_freq": 1, "gradient_steps": 2, "batch_size": 32},
    ]
    for bad in ({}, {"learning_rate": []}, {"train_freq+gradient_steps": [[4, 1], [1]]}, {"a+b": [3]}):
        with pytest.raises(ConfigError):
            tuning.expand_grid(bad)


def test_candidates_are_the_grid_merged_over_test_agent_with_the_tuning_horizon():
    config = load_config("cartpoles", "small")
    candidates, jobs, tasks = tuning.plan_tuning("cartpoles", config)
    assert len(candidates) == 16 and len(jobs) == 16 * 3 * 2 and sorted(tasks) == [0, 1, 2]
    assert candidates[0].overrides == {"learning_rate": 0.00025, "target_update_interval": 250, "train_freq": 4,
                                       "gradient_steps": 1, "exploration_fraction": 0.1}
    assert candidates[-1].overrides == {"learning_rate": 0.001, "target_update_interval": 1000, "train_freq": 1,
                                        "gradient_steps": 1, "exploration_fraction": 0.3}
    for c in candidates:
        test = c.config["test"]
        assert test["agent"] == {**config["test"]["agent"], **c.overrides}
        assert (test["total_gradient_steps"], test["eval_interval"]) == (10000, 500)
        assert test["n_eval_episodes"] == config["test"]["n_eval_episodes"]
        assert {k: v for k, v in c.config.items() if k != "test"} == {k: v for k, v in config.items() if k != "test"}
    assert all(job.kind == META_TEST and job.method == "no_shaping" and job.case == "shaping" for job in jobs)


@pytest.mark.parametrize("domain", ["cartpoles", "mazes"])
def test_jobs_use_the_seeds_meta_training_tasks_only(domain):
    config = load_config(domain, "small")
    _, jobs, tasks = tuning.plan_tuning(domain, config)
    distribution = get_domain(domain).make_distribution(config.get("distribution"))
    n_train, n_test = config["split"]["n_train"], config["split"]["n_test"]
    splits = {s: distribution.split(n_train, n_test, seed=s) for s in range(5)}
    every_test_task = {t.index for _, test in splits.values() for t in test}
    for seed, chosen in tasks.items():
        train = [t.index for t in splits[seed][0]]
        assert len(chosen) == 2 and set(chosen) <= set(train) and not set(chosen) & every_test_task
        assert list(chosen) == [k for k in train if k not in every_test_task][:2]  # the first of them
    assert {(job.seed, job.task_index) for job in jobs} == {(s, k) for s, chosen in tasks.items() for k in chosen}


def test_a_train_task_that_another_seed_meta_tests_on_is_skipped(monkeypatch):
    config = load_config("cartpoles", "small")
    distribution = get_domain("cartpoles").make_distribution(config.get("distribution"))
    first = distribution.split(config["split"]["n_train"], config["split"]["n_test"], seed=0)[0][0].index
    real = type(distribution).split

    def split(self, n_train, n_test, seed):  # seed 3 meta-tests on seed 0's first meta-training task
        train, test = real(self, n_train, n_test, seed)
        if seed == 3:
            test.tasks[0] = self.task(first)
        return train, test

    monkeypatch.setattr(type(distribution), "split", split)
    _, _, tasks = tuning.plan_tuning("cartpoles", config, seeds=[0])
    assert first not in tasks[0] and len(tasks[0]) == 2


def test_job_ids_do_not_collide_and_the_sweeps_ids_are_unchanged():
    config = load_config("cartpoles", "small")
    candidates, jobs, _ = tuning.plan_tuning("cartpoles", config)
    assert len({job.id for job in jobs}) == len(jobs) and len({c.id for c in candidates}) == len(candidates)
    assert all(job.id.startswith(f"candidates/{job.prefix.split('/')[1]}/seed{job.seed}/test/shaping/no_shaping/")
               for job in jobs)
    sweep_jobs, splits = plan("cartpoles", "shaping", config, [0], ["ours", "no_shaping"])
    assert [job.id for job in sweep_jobs] == ["seed0/meta/ours", "seed0/prior_quality/ours"] + [
        f"seed0/test/shaping/{name}/task{k}" for name in ("ours", "no_shaping") for k in splits[0].test]
    assert all(job.prefix == "" for job in sweep_jobs) and sweep_jobs[0].kind == META_TRAIN


def test_a_setting_the_stock_agent_does_not_take_is_refused_before_any_job():
    config = merge(load_config("cartpoles", "smoke"), {"tune": {"grid": {"learning_rat": [0.1]}}})
    with pytest.raises(ConfigError, match="DQN takes no \\['learning_rat'\\]"):
        tuning.plan_tuning("cartpoles", config)
    with pytest.raises(ConfigError, match="no tune section"):
        tuning.plan_tuning("cartpoles-continuous", load_config("cartpoles-continuous", "smoke"))


def test_selection_takes_the_best_mean_auc_then_the_final_return(tmp_path, monkeypatch):
    """Synthetic curves on checkpoints 0, 20, 40 for 3 tasks: the mean AUC decides, not its median or the final
    return; on a tie of the mean AUC the higher final return wins."""
    document = yaml.safe_load(config_path("cartpoles").read_text())
    document["smoke"]["tune"].update(seeds=[0], tasks_per_seed=3)
    path = tmp_path / "cartpoles.yaml"
    path.write_text(yaml.safe_dump(document))
    flat, rise, zero = [10, 10, 10], [0, 0, 40], [0, 0, 0]  # AUC 10, 10, 0 (trapezoids / 40); finals 10, 40, 0
    curves = [[flat] * 3,                      # mean AUC 10, final 10
              [rise] * 3,                      # mean AUC 10, final 40: ties candidate 0, wins on the final return
              [rise, rise, zero],              # mean AUC 6.67, but the best median final return
              [[36, 36, 36], zero, zero]]      # mean AUC 12 (median 0): chosen
    candidates, jobs, tasks = tuning.plan_tuning("cartpoles", load_config("cartpoles", "smoke", path))

    def fake_run_jobs(jobs, out, backend, *args):
        results = {}
        for job in jobs:
            i = next(n for n, c in enumerate(candidates) if c.prefix == job.prefix)
            returns = curves[i][tasks[job.seed].index(job.task_index)]
            results[job.id] = {"job": job.id, "seed": job.seed, "task_index": job.task_index, "env_steps": 7,
                               "updates": 40, "wall_time_s": 1.0,
                               "curve": {"gradient_steps": [0, 20, 40], "returns": returns}}
        return results

    monkeypatch.setattr(tuning, "run_jobs", fake_run_jobs)
    record = tuning.tune("cartpoles", "smoke", tmp_path / "out", workers=1, progress=False, config_file=path)
    order = [next(n for n, c in enumerate(candidates) if c.id == r["id"]) for r in record["candidates"]]
    assert order == [3, 1, 0, 2]
    best = record["candidates"][0]
    assert best["overrides"] == candidates[3].overrides and best["rank"] == 1
    assert best["auc"] == {"mean": 12.0, "median": 0.0} and best["final_return"] == {"mean": 12.0, "median": 0.0}
    assert [t["auc"] for t in best["per_task"]] == [36.0, 0.0, 0.0]
    assert record["candidates"][1]["reaches_80pct_at"] == 40 and record["candidates"][2]["reaches_80pct_at"] is None
    assert best["curve"] == {"gradient_steps": [0, 20, 40], "mean": [12.0, 12.0, 12.0], "median": [0.0, 0.0, 0.0]}
    assert best["reaches_80pct_at"] is None  # a median curve that stays at 0 has no 80% step
    table = (tmp_path / "out" / "TUNING.md").read_text()
    assert table.count("**(chosen)**") == 1 and f"`{best['id']}`" in table
    assert "median curve goes from 0.00 to 0.00: it ends no higher than it starts" in table  # not "rises"


def test_the_80_percent_step_is_measured_from_the_first_value():
    assert tuning.reaches_fraction([0, 10, 20, 30], [20.0, 160.0, 170.0, 200.0]) == 20  # 20 + 0.8 * 180 = 164
    assert tuning.reaches_fraction([0, 10, 20], [-10.0, -1.0, 0.0]) == 10  # -10 + 0.8 * 10 = -2
    assert tuning.reaches_fraction([0, 10], [16.0, 16.0]) is None and tuning.reaches_fraction([0, 10], [5, 1]) is None


def test_smoke_tuning_writes_its_table_and_resumes(smoke, monkeypatch):
    out, record = smoke
    candidates, jobs, tasks = tuning.plan_tuning("cartpoles", load_config("cartpoles", "smoke"))
    assert [c["id"] for c in sorted(record["candidates"], key=lambda c: [x.id for x in candidates].index(c["id"]))] \
        == [c.id for c in candidates]
    on_disk = json.loads((out / "tuning.json").read_text())
    assert on_disk["candidates"] == record["candidates"] and on_disk["command"].startswith("sb3-metashape tune")
    for c in record["candidates"]:
        assert [(t["seed"], t["task_index"]) for t in c["per_task"]] == [(s, k) for s in tasks for k in tasks[s]]
        assert len(c["curve"]["mean"]) == len(c["curve"]["gradient_steps"]) == 3 and c["env_steps"] > 0
    table = (out / "TUNING.md").read_text()
    assert table.count("**(chosen)**") == 1 and table.count("\n| ") == 1 + len(candidates)
    assert (out / "tuning_curves.png").stat().st_size > 1000
    assert all(job.result_path(out).exists() for job in jobs)

    monkeypatch.setattr(backends, "execute_job", lambda *args: pytest.fail("a finished job ran again"))
    again = tuning.tune("cartpoles", "smoke", out, workers=1, progress=False)
    assert again["candidates"] == record["candidates"]

    monkeypatch.undo()
    ran, real = [], runner.execute_job
    monkeypatch.setattr(backends, "execute_job", lambda job, *args: ran.append(job.id) or real(job, *args))
    jobs[3].result_path(out).unlink()
    tuning.tune("cartpoles", "smoke", out, workers=1, progress=False)
    assert ran == [jobs[3].id]


def test_command_line(smoke, tmp_path, capsys):
    out, _ = smoke
    assert main(["tune", "--domain", "cartpoles", "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    assert "see" in capsys.readouterr().err
    assert main(["tune", "--domain", "cartpoles-continuous", "--out", str(tmp_path), "--no-progress"]) == 1
    assert "no tune section" in capsys.readouterr().err


def test_a_method_tuning_meta_trains_once_per_seed_where_the_sweep_looks(tmp_path):
    """``--method``: the grid is merged over ``test.method_agents.<method>`` only, on the sweep's horizon, on tasks
    held out from the seed's meta-training and from every seed's meta-testing; one meta-train job per seed, shared by
    the candidates, is the sweep's own job (same id, key and folder) when both are given the same meta folder."""
    config = load_config("cartpoles", "small")
    candidates, jobs, tasks = tuning.plan_tuning("cartpoles", config, method="policy_maml", meta_out=tmp_path)
    grid = config["tune"]["methods"]["policy_maml"]["grid"]["learning_rate"]
    assert [c.overrides for c in candidates] == [{"learning_rate": value} for value in grid]
    distribution = get_domain("cartpoles").make_distribution(config.get("distribution"))
    n_train, n_test = config["split"]["n_train"], config["split"]["n_test"]
    splits = {s: distribution.split(n_train, n_test, seed=s) for s in range(5)}
    every_test_task = {t.index for _, test in splits.values() for t in test}
    for seed, chosen in tasks.items():
        longer = [t.index for t in distribution.split(n_train, n_test + 10, seed=seed)[1]][n_test:]
        assert list(chosen) == [k for k in longer if k not in every_test_task][:2]
        assert not set(chosen) & ({t.index for t in splits[seed][0]} | every_test_task)
    trainers = [job for job in jobs if job.kind == META_TRAIN]
    assert jobs[: len(trainers)] == trainers and [job.seed for job in trainers] == sorted(tasks)
    sweep, _ = plan("cartpoles", "adaptation", config, sorted(tasks), ["policy_maml"], meta_out=tmp_path)
    assert [(j.id, j.key, j.folder(tmp_path / "a")) for j in trainers] == \
        [(j.id, j.key, j.folder(tmp_path / "b")) for j in sweep if j.kind == META_TRAIN]
    testers = jobs[len(trainers):]
    assert len(testers) == len(candidates) * sum(len(t) for t in tasks.values())
    assert all(job.case == "adaptation" and job.method == "policy_maml" and job.dependency is trainers[
        sorted(tasks).index(job.seed)] and (job.seed, job.task_index) in {(s, k) for s in tasks for k in tasks[s]}
        for job in testers)

    def without_own(test):
        return {key: value for key, value in test.items() if key != "method_agents"}

    for c in candidates:
        assert c.config["test"]["method_agents"]["policy_maml"] == c.overrides == c.settings
        assert without_own(c.config["test"]) == without_own(config["test"])  # the sweep's agent and horizon
        assert c.settings_key == "test.method_agents.policy_maml"
    assert len({c.id for c in candidates}) == len(candidates)


def test_a_method_tuning_needs_an_adaptation_method_with_a_grid(tmp_path):
    config = load_config("cartpoles", "small")
    with pytest.raises(ConfigError, match="unknown keys \\['seeds'\\]"):
        tuning.plan_tuning("cartpoles", merge(config, {"tune": {"methods": {"norml": {"seeds": [0]}}}}),
                           method="norml")
    with pytest.raises(ConfigError, match="does not meta-train"):
        tuning.plan_tuning("cartpoles", config, meta_out=tmp_path)
    with pytest.raises(ConfigError, match="lirpg_meta has no adaptation agent"):
        tuning.plan_tuning("cartpoles", config, method="lirpg_meta", case="adaptation")
    with pytest.raises(ConfigError, match=r"ours takes part in the cases \['shaping', 'adaptation'\].*--case"):
        tuning.plan_tuning("cartpoles", config, method="ours")
    with pytest.raises(ConfigError, match="a case needs a method"):
        tuning.plan_tuning("cartpoles", config, case="shaping")
    # without a grid of its own a method takes tune.grid, whose data per gradient step every method shares
    with pytest.raises(ConfigError, match=r"tune.grid: .*\['gradient_steps', 'train_freq'\] are the same for every"):
        tuning.plan_tuning("cartpoles", config, method="ours", case="adaptation")
    typo = merge(config, {"tune": {"methods": {"ours": {"grid": {"learning_rat": [0.1]}}}}})
    with pytest.raises(ConfigError, match=r"tune.methods.ours.grid: test.shaping_agents.ours: DQN takes no "):
        tuning.plan_tuning("cartpoles", typo, method="ours", case="shaping")
    with pytest.raises(ConfigError, match="unknown method"):
        tuning.plan_tuning("cartpoles", config, method="no_such_method")


def test_a_method_tuning_of_a_method_that_does_not_meta_train_has_no_meta_job():
    config = merge(load_config("mazes", "smoke"),
                   {"tune": {"methods": {"random_noise": {"grid": {"target_update_interval": [50]}}}}})
    _, jobs, _ = tuning.plan_tuning("mazes", config, method="random_noise", case="adaptation")
    assert jobs and all(job.kind == META_TEST and job.dependency is None for job in jobs)


def test_a_methods_own_settings_are_in_its_meta_test_keys_only():
    """A config without ``test.method_agents`` keys every job as before it existed; an entry changes only its
    method's adaptation jobs, and an empty one none."""
    config = load_config("cartpoles", "small")
    bare = {**config, "test": {k: v for k, v in config["test"].items() if k != "method_agents"}}
    methods = ["ours", "policy_maml"]
    before, _ = plan("cartpoles", "adaptation", bare, [0], methods)
    changed = merge(bare, {"test": {"method_agents": {"policy_maml": {"learning_rate": 0.123}, "ours": {}}}})
    after, _ = plan("cartpoles", "adaptation", changed, [0], methods)
    assert [job.id for job in before] == [job.id for job in after]
    for old, new in zip(before, after):
        assert (old.key != new.key) == (old.kind == META_TEST and old.method == "policy_maml"), old.id
    ours = merge(bare, {"test": {"method_agents": {"ours": {"learning_rate": 0.1}}}})
    shaped = merge(bare, {"test": {"shaping_agents": {"ours": {"learning_rate": 0.1}}}})
    for case, moves in (("shaping", False), ("adaptation", True)):
        old, new, other = (plan("cartpoles", case, c, [0], ["ours"])[0][-1] for c in (bare, ours, shaped))
        assert (old.key != new.key) == moves and (old.key != other.key) == (not moves), case
    assert [x.id for x in tuning.plan_tuning("cartpoles", bare)[0]] == \
        [x.id for x in tuning.plan_tuning("cartpoles", changed)[0]]
    for entry in ({"lirpg_meta": {"learning_rate": 0.1}}, {"policy_maml": 0.1}, {"no_such_method": {}}):
        with pytest.raises(ValueError, match="test.method_agents"):
            plan("cartpoles", "adaptation", merge(config, {"test": {"method_agents": entry}}), [0], ["ours"])
    with pytest.raises(ValueError, match="test.shaping_agents.vanilla_maml: needs a method of the shaping case"):
        plan("cartpoles", "shaping", merge(config, {"test": {"shaping_agents": {"vanilla_maml": {}}}}), [0],
             ["ours"])


@pytest.mark.parametrize("method, agent", [("policy_maml", "PolicyGradient"), ("rainbow_naive_averaging", "Rainbow"),
                                           ("ours", "AdaptiveShapingDQN"), ("mql", "MQLMetaTestDQN")])
def test_a_methods_own_argument_its_agent_does_not_take_is_refused_before_any_job(method, agent):
    """A typo in ``test.method_agents.<method>`` is named with the agent's class when the sweep is planned (Rainbow's
    ``load`` would take it silently); the agent's own arguments and those of its base classes pass."""
    config = load_config("cartpoles", "small")
    with pytest.raises(ValueError, match=rf"test.method_agents.{method}: {agent} takes no \['learnin_rate'\]"):
        plan("cartpoles", "adaptation", merge(config, {"test": {"method_agents": {method: {"learnin_rate": 0.1}}}}),
             [0], [method])
    with pytest.raises(ValueError, match=r"takes no \['kwargs'\]"):  # the name of **kwargs is not an argument
        plan("cartpoles", "adaptation", merge(config, {"test": {"method_agents": {method: {"kwargs": {}}}}}), [0],
             [method])
    with pytest.raises(ValueError, match=r"\[.learning_starts.\] are the same for every method"):
        plan("cartpoles", "adaptation", merge(config, {"test": {"method_agents": {method: {"learning_starts": 32}}}}),
             [0], [method])
    valid = {"learning_rate": 0.1, "target_update_interval": 500} if method != "policy_maml" else \
        {"learning_rate": 0.1}
    plan("cartpoles", "adaptation", merge(config, {"test": {"method_agents": {method: valid}}}), [0], [method])


def test_smoke_method_tuning_moves_the_agent_and_resumes(tmp_path, monkeypatch):
    """Two step sizes of POLICY-BASED MAML's meta-test give different curves from the same meta-training (which
    runs once per seed and is not run again on resume)."""
    record = tuning.tune("cartpoles", "smoke", tmp_path, workers=1, progress=False, method="policy_maml")
    assert record["method"] == "policy_maml" and record["case"] == "adaptation"
    assert record["settings_key"] == "test.method_agents.policy_maml"
    assert sorted(c["agent"]["learning_rate"] for c in record["candidates"]) == [0.01, 0.1]
    first, second = ([t["auc"] for t in c["per_task"]] for c in record["candidates"])
    assert first != second
    assert all((tmp_path / f"seed{seed}" / "meta" / "policy_maml" / "model.zip").exists() for seed in (0, 1))
    table = (tmp_path / "TUNING.md").read_text()
    assert "--method policy_maml" in table and "As `test.method_agents.policy_maml`:" in table
    monkeypatch.setattr(backends, "execute_job", lambda *args: pytest.fail("a finished job ran again"))
    assert tuning.tune("cartpoles", "smoke", tmp_path, workers=1, progress=False,
                       method="policy_maml")["candidates"] == record["candidates"]


def _config_with(tmp_path, name: str, smoke: dict) -> str:
    """The packaged CartPoles config with ``smoke`` merged into its smoke block, as file ``name``."""
    data = yaml.safe_load(config_path("cartpoles").read_text())
    data["smoke"] = merge(data["smoke"], smoke)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_a_shaping_methods_own_tuning_reads_the_sweeps_meta_training_on_held_out_tasks(tmp_path):
    """``--method ours --case shaping``: the grid is merged over ``test.shaping_agents.ours`` (the stock agent's
    settings with OURS' prior, over ``test.agent``); the candidates meta-test the sweep's own meta-training on the
    held-out tasks of a method tuning."""
    config = merge(load_config("cartpoles", "small"),
                   {"tune": {"methods": {"ours": {"grid": {"learning_rate": [0.001, 0.0001], "n_steps": [1, 3]}}}}})
    candidates, jobs, tasks = tuning.plan_tuning("cartpoles", config, method="ours", case="shaping", meta_out=tmp_path)
    _, _, held_out = tuning.plan_tuning("cartpoles", config, method="policy_maml")
    assert tasks == held_out and len(candidates) == 4
    for c in candidates:
        assert c.config["test"]["shaping_agents"]["ours"] == c.overrides == c.settings
        assert c.config["test"]["agent"] == config["test"]["agent"] and c.settings_key == "test.shaping_agents.ours"
    trainers = [job for job in jobs if job.kind == META_TRAIN]
    sweep, _ = plan("cartpoles", "shaping", config, sorted(tasks), ["ours"], meta_out=tmp_path)
    assert [(j.id, j.key) for j in trainers] == [(j.id, j.key) for j in sweep if j.kind == META_TRAIN]
    testers = jobs[len(trainers):]
    assert len(testers) == 4 * sum(len(t) for t in tasks.values())
    assert all(job.case == "shaping" and job.dependency in trainers for job in testers)
    no_shaping, no_jobs, _ = tuning.plan_tuning("cartpoles", merge(config, {"tune": {"methods": {
        "no_shaping": config["tune"]["methods"]["ours"]}}}), method="no_shaping")
    assert {c.id for c in no_shaping}.isdisjoint(c.id for c in candidates) and all(
        job.dependency is None and job.case == "shaping" for job in no_jobs)


def test_smoke_tuning_of_a_shaping_methods_own_settings_moves_its_agent_only(tmp_path):
    """Two n-step settings of the stock agent shaped by OURS give different curves; the sweep with the chosen entry
    in ``test.shaping_agents`` moves OURS' shaping jobs and no other, and the shared mode drops it."""
    grid = _config_with(tmp_path, "grid.yaml", {"tune": {"methods": {"ours": {"grid": {"n_steps": [1, 3]}}}}})
    record = tuning.tune("cartpoles", "smoke", tmp_path / "tune", workers=1, progress=False, config_file=grid,
                         method="ours", case="shaping", meta_out=tmp_path / "meta")
    assert record["settings_key"] == "test.shaping_agents.ours" and record["case"] == "shaping"
    first, second = ([t["auc"] for t in c["per_task"]] for c in record["candidates"])
    assert first != second
    table = (tmp_path / "tune" / "TUNING.md").read_text()
    assert "--method ours --case shaping" in table and "As `test.shaping_agents.ours`:" in table
    assert "DQN shaped by ours" in table
    chosen = _config_with(tmp_path, "chosen.yaml", {"test": {"shaping_agents": {"ours": {"n_steps": 3}}}})
    summaries = {mode: sweep.reproduce("cartpoles", "shaping", "smoke", seeds=[0], methods=["ours", "no_shaping"],
                                       out=tmp_path / mode, workers=1, progress=False, config_file=chosen,
                                       meta_out=tmp_path / "meta", agent_settings=mode)
                 for mode in ("per-method", "shared")}
    per_method, shared = summaries["per-method"], summaries["shared"]
    assert per_method["methods"]["no_shaping"] == shared["methods"]["no_shaping"]

    def keys(mode, name):
        return {json.loads(p.read_text())["key"] for p in (tmp_path / mode / "seed0/test/shaping" / name).iterdir()}

    assert keys("per-method", "no_shaping") == keys("shared", "no_shaping")
    assert keys("per-method", "ours").isdisjoint(keys("shared", "ours"))
    job = next(j for j in plan("cartpoles", "shaping", load_config("cartpoles", "smoke", chosen), [0], ["ours"],
                               meta_out=tmp_path / "meta")[0] if j.kind == META_TEST)
    agent = make_agent(get_method("ours"), job.context(), "shaping", job.task_index, job.dependency.folder(tmp_path))
    assert agent.n_steps == 3 and agent.learning_rate == load_config("cartpoles", "smoke")["test"]["agent"][
        "learning_rate"]
    assert per_method["run"]["agents"]["own"] == {"ours": {"n_steps": 3}} and shared["run"]["agents"]["own"] == {}
    assert "| OURS | n_steps 3 |" in (tmp_path / "per-method" / "REPORT.md").read_text()
    assert "One setting for all (`--agent-settings shared`)" in (tmp_path / "shared" / "REPORT.md").read_text()
    with pytest.raises(sweep.SweepFolderError, match="shared agent settings"):
        sweep.reproduce("cartpoles", "shaping", "smoke", seeds=[0], out=tmp_path / "shared", workers=1,
                        progress=False, config_file=chosen, meta_out=tmp_path / "meta")


# --- a method's own meta-training settings (``meta.*`` grid keys, ``method_meta``) ---------------------------
def test_own_meta_settings_change_that_methods_meta_training_only():
    """``method_meta.ours`` is OURS' ``meta`` for its meta-training job (and so VANILLA MAML's, which reads it); the
    other methods' meta-trainings, and OURS' without own settings, keep their keys."""
    config = load_config("cartpoles", "smoke")
    own = merge(config, {"method_meta": {"ours": {"inner_learning_rate": 0.001}}})
    methods = ["ours", "naive_averaging", "vanilla_maml"]
    before, _ = plan("cartpoles", "adaptation", config, [0], methods)
    after, _ = plan("cartpoles", "adaptation", own, [0], methods)
    changed = {a.id for a, b in zip(after, before) if a.key != b.key}
    assert [b.id for b in before] == [a.id for a in after]
    assert changed == {j.id for j in after if j.method != "naive_averaging"}  # and OURS' prior quality
    assert "seed0/meta/ours" in changed
    ours = next(j for j in after if j.id == "seed0/meta/ours")
    assert ours.context().config["meta"] == {**config["meta"], "inner_learning_rate": 0.001}
    same = merge(config, {"method_meta": {"ours": {}}})
    assert [j.key for j in plan("cartpoles", "adaptation", same, [0], methods)[0]] == [j.key for j in before]


@pytest.mark.parametrize("entry, problem", [
    ({"no_shaping": {"learning_rate": 0.1}}, "needs a method that meta-trains as MultiTaskDQN"),
    ({"policy_maml": {"learning_rate": 0.1}}, "needs a method that meta-trains as MultiTaskDQN"),
    ({"ours": {"steps_per_task": 10}}, r"\['steps_per_task'\] are the same for every method"),
    ({"naive_averaging": {"inner_learning_rate": 0.1}}, r"NaiveAveragingDQN takes no \['inner_learning_rate'\]"),
])
def test_own_meta_settings_that_would_be_unused_or_unfair_are_refused(entry, problem):
    config = merge(load_config("cartpoles", "smoke"), {"method_meta": entry})
    with pytest.raises(ValueError, match=problem):
        plan("cartpoles", "shaping", config, [0], ["ours", "no_shaping"])


def test_a_meta_grid_meta_trains_each_candidate_and_shares_the_configs_own_with_the_sweep(tmp_path):
    config = load_config("cartpoles", "smoke")
    alpha = config["meta"]["inner_learning_rate"]
    grid = {"meta.inner_learning_rate": [alpha, alpha / 10]}
    candidates, jobs, tasks = tuning.plan_tuning("cartpoles", config, method="ours", case="shaping",
                                                 meta_out=tmp_path, grid=grid)
    assert [c.meta_settings for c in candidates] == [{"inner_learning_rate": a} for a in (alpha, alpha / 10)]
    assert all(c.settings == config["test"].get("shaping_agents", {}).get("ours", {}) for c in candidates)
    trainers = [job for job in jobs if job.kind == META_TRAIN]
    sweep, _ = plan("cartpoles", "shaping", config, sorted(tasks), ["ours"], meta_out=tmp_path)
    shared = [j for j in sweep if j.kind == META_TRAIN]
    def same(job):
        return job.id, job.key, job.home, job.config

    assert [same(j) for j in trainers[: len(shared)]] == [same(j) for j in shared]  # the config's alpha: the sweep's
    own = trainers[len(shared):]
    assert [j.id for j in own] == [f"{candidates[1].prefix}/seed{s}/meta/ours" for s in sorted(tasks)]
    assert all(j.context().config["meta"]["inner_learning_rate"] == alpha / 10 for j in own)
    for job in jobs:
        if job.kind == META_TEST:
            assert job.dependency in (trainers[: len(shared)] if job.prefix == candidates[0].prefix else own)
            assert job.dependency.seed == job.seed
    with pytest.raises(ConfigError, match="no_shaping does not meta-train"):
        tuning.plan_tuning("cartpoles", config, method="no_shaping", grid=grid)
    with pytest.raises(ConfigError, match="belong to a method that meta-trains"):
        tuning.plan_tuning("cartpoles", config, grid=grid)


def test_smoke_meta_grid_tuning_from_the_command_line(tmp_path, capsys):
    out = tmp_path / "tune"
    assert main(["tune", "--domain", "cartpoles", "--out", str(out), "--method", "ours", "--case", "shaping",
                 "--grid", "meta.inner_learning_rate=0.01,0.0001", "--workers", "1", "--no-progress"]) == 0
    record = json.loads((out / "tuning.json").read_text())
    assert record["meta_key"] == "method_meta.ours"
    assert "--grid meta.inner_learning_rate=0.01,0.0001" in record["command"]
    assert sorted(c["meta"]["inner_learning_rate"] for c in record["candidates"]) == [0.0001, 0.01]
    first, second = ([t["auc"] for t in c["per_task"]] for c in record["candidates"])
    assert first != second  # two priors
    table = (out / "TUNING.md").read_text()
    best = record["candidates"][0]["meta"]["inner_learning_rate"]
    assert "and as `method_meta.ours`" in table and f"inner_learning_rate: {best}" in table
    from sb3_metashape.meta_dqn import MetaDQN
    chosen = next(c for c in record["candidates"] if c["meta"]["inner_learning_rate"] == 0.0001)
    model = MetaDQN.load(out / f"candidates/{chosen['id']}/seed0/meta/ours/model.zip", device="cpu")
    assert model.inner_learning_rate == 0.0001
    with pytest.raises(SystemExit):
        main(["tune", "--domain", "cartpoles", "--out", str(out), "--grid", "no-values"])
    assert "a grid axis looks like setting=v1,v2" in capsys.readouterr().err
