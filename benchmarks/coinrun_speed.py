"""Where the time of a CoinRun sweep goes: procgen stepping, and each network call of its jobs.

``--part env``: steps per second of raw procgen gym3 against the SB3 VecEnv of ``CoinRunLevels``. Every
configuration steps random actions (drawn before timing) and reports env steps per second (one step of an n-env
VecEnv counts n) by wall clock and by process CPU time, each the median of ``--repeats`` runs.

``--part jobs``: milliseconds per call of what a sweep's jobs repeat, on the real objects the runner builds at
``--scale`` (one torch thread): an env step, the greedy action of the stock DQN (NatureCNN, one frame), the
potential ``V_theta(s)`` of a meta-learned prior (one frame), a DQN gradient step, an Algorithm 2 gradient step, and
a meta-update of OURS (MetaDQN, second order) and of NAIVE AVERAGING; then the share of each in one meta-test job
(shaping case) and one meta-training job of that scale.

In both parts the configurations take turns run by run, so that load from other processes spreads over all::

    OMP_NUM_THREADS=1 python benchmarks/coinrun_speed.py [--part env|jobs|all] [--steps 10000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from procgen import ProcgenGym3Env

from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.experiments.config import load_config
from sb3_metashape.experiments.domains import get_domain
from sb3_metashape.experiments.evaluation import checkpoints, make_agent
from sb3_metashape.experiments.methods import MODEL_FILE, PRIOR_FILE, get_method
from sb3_metashape.shaping.prior import Prior
from sb3_metashape.tasks.coinrun import CoinRunEnv, CoinRunVecEnv


Speed = tuple[float, float]  # env steps per second by wall clock and by CPU time


def _timed(step: Callable[[np.ndarray], object], actions: np.ndarray) -> Speed:
    """Env steps per second of ``step`` over the rows of ``actions``."""
    wall, cpu = time.perf_counter(), time.process_time()
    for row in actions:
        step(row)
    return actions.size / (time.perf_counter() - wall), actions.size / (time.process_time() - cpu)


def raw_gym3(n: int, actions: np.ndarray, num_threads: int) -> Speed:
    """One ``ProcgenGym3Env`` with ``n`` sub-envs (levels not pinned: the baseline)."""
    env = ProcgenGym3Env(num=n, env_name="coinrun", distribution_mode="easy", num_levels=1, start_level=0,
                         num_threads=num_threads)

    def step(row: np.ndarray) -> None:
        env.act(row)
        env.observe()

    speed = _timed(step, actions.astype(np.int32))
    env.close()
    return speed


def raw_gym3_list(n: int, actions: np.ndarray, num_threads: int) -> Speed:
    """``n`` one-level ``ProcgenGym3Env`` objects stepped one after another (the alternative to pinning)."""
    envs = [ProcgenGym3Env(num=1, env_name="coinrun", distribution_mode="easy", num_levels=1, start_level=k,
                           num_threads=num_threads) for k in range(n)]

    def step(row: np.ndarray) -> None:
        for env, action in zip(envs, row):
            env.act(action[None])
        for env in envs:
            env.observe()

    speed = _timed(step, actions.astype(np.int32))
    for env in envs:
        env.close()
    return speed


def vec_env(n: int, actions: np.ndarray, num_threads: int) -> Speed:
    """``CoinRunVecEnv`` over levels ``0 .. n-1`` (what ``CoinRunLevels.make_vec_env`` builds)."""
    env = CoinRunVecEnv(list(range(n)), num_threads=num_threads)
    env.reset()
    speed = _timed(env.step, actions)
    env.close()
    return speed


def gymnasium_env(n: int, actions: np.ndarray, num_threads: int) -> Speed:
    """``CoinRunEnv`` (what ``CoinRunLevels.make_env`` builds), reset at episode ends; always one env, no threads."""
    env = CoinRunEnv(0)
    env.reset()

    def step(row: np.ndarray) -> None:
        _, _, terminated, truncated, _ = env.step(row[0])
        if terminated or truncated:
            env.reset()

    speed = _timed(step, actions)
    env.close()
    return speed


def job_parts(scale: str, seed: int) -> dict[str, Callable[[], object]]:
    """One call of each repeated part of a CoinRun sweep at ``scale``, on the objects the runner builds."""
    config = load_config("coinrun", scale)
    ctx = get_domain("coinrun").context(config, seed)
    train, test = ctx.distribution.split(config["split"]["n_train"], config["split"]["n_test"], seed=seed)
    meta = config["meta"]
    one_iteration = meta["meta_batch_size"] * meta["steps_per_task"]  # fills each meta-batch task's buffer
    meta_models = {name: get_method(name).meta_train.model(ctx, train).learn(one_iteration)
                   for name in ("ours", "naive_averaging")}
    folder = Path(tempfile.mkdtemp(prefix="coinrun_speed_"))
    meta_models["ours"].save(folder / MODEL_FILE)
    meta_models["ours"].save_prior(folder / PRIOR_FILE)
    prior = Prior.load(folder / PRIOR_FILE)
    task = test[0].index
    agents = {case: make_agent(get_method("ours"), ctx, case, task, folder) for case in ("shaping", "adaptation")}
    agent_config = config["test"]["agent"]
    for agent in agents.values():
        agent.learn(agent_config["learning_starts"] + agent_config["batch_size"])
    env = test[0].make_env()
    frame, _ = env.reset(seed=seed)
    actions = iter(np.random.default_rng(seed).integers(15, size=10**7))

    def env_step() -> None:
        _, _, terminated, truncated, _ = env.step(next(actions))
        if terminated or truncated:
            env.reset()

    batch = agent_config["batch_size"]
    meta_batch_frames = np.repeat(frame[None], meta["meta_batch_size"], axis=0)
    return {
        "env step": env_step,
        "greedy action (NatureCNN)": lambda: agents["shaping"].predict(frame, deterministic=True),
        "potential V_theta(s)": lambda: prior(frame[None]),
        "meta-batch actions (MD3QN)": lambda: meta_models["ours"].predict(meta_batch_frames, deterministic=True),
        "DQN gradient step": lambda: agents["shaping"].train(1, batch),
        "Algorithm 2 gradient step": lambda: agents["adaptation"].train(1, batch),
        "meta-update, OURS": lambda: meta_models["ours"].train(1, meta["batch_size"]),
        "meta-update, NAIVE AVERAGING": lambda: meta_models["naive_averaging"].train(1, meta["batch_size"]),
    }


def job_shares(ms: dict[str, float], config: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Seconds per part of one shaping-case meta-test job and one OURS meta-training job of ``config``."""
    test, agent, meta = config["test"], config["test"]["agent"], config["meta"]
    gradient_steps = test["total_gradient_steps"]
    env_steps = agent["learning_starts"] + gradient_steps * agent["train_freq"] / agent["gradient_steps"]
    eval_steps = len(checkpoints(config)) * test["n_eval_episodes"] * config["distribution"]["max_episode_steps"]
    meta_updates = meta["total_timesteps"] // meta["steps_per_task"] // meta["meta_batch_size"] * meta["gradient_steps"]
    act = ms["greedy action (NatureCNN)"] + ms["env step"]
    return {
        "meta-test job (shaping)": {
            "env steps (training)": env_steps * ms["env step"] / 1000,
            "actions (at most)": env_steps * ms["greedy action (NatureCNN)"] / 1000,
            "potentials": env_steps * ms["potential V_theta(s)"] / 1000,
            "gradient steps": gradient_steps * ms["DQN gradient step"] / 1000,
            "evaluation (at most)": eval_steps * act / 1000,
        },
        "meta-training job (OURS)": {
            "env steps": meta["total_timesteps"] * ms["env step"] / 1000,
            "actions": meta["total_timesteps"] / meta["meta_batch_size"] * ms["meta-batch actions (MD3QN)"] / 1000,
            "meta-updates": meta_updates * ms["meta-update, OURS"] / 1000,
        },
    }


def jobs_part(scale: str, seed: int, calls: int, repeats: int) -> None:
    """Print the milliseconds per call of each part and its share of one job of each kind."""
    set_torch_threads(1)
    parts = job_parts(scale, seed)
    runs: dict[str, list[float]] = {name: [] for name in parts}
    for _ in range(repeats):
        for name, call in parts.items():
            start = time.perf_counter()
            for _ in range(calls):
                call()
            runs[name].append(1000 * (time.perf_counter() - start) / calls)
    ms = {name: statistics.median(values) for name, values in runs.items()}
    print(f"ms per call, median of {repeats} runs of {calls} calls, one torch thread, coinrun scale {scale}")
    for name, value in ms.items():
        print(f"{name:32s} {value:9.2f}")
    for job, seconds in job_shares(ms, load_config("coinrun", scale)).items():
        total = sum(seconds.values())
        print(f"{job}: ~{total:,.0f} s")
        for name, value in seconds.items():
            print(f"  {name:30s} {value:9,.0f} s {100 * value / total:5.1f}%")


def env_part(steps: int, repeats: int, num_threads: int) -> None:
    """Print the env steps per second of each way to step CoinRun."""
    configs: list[tuple[str, int, Callable[[int, np.ndarray, int], Speed]]] = [
        ("raw gym3, 1 env", 1, raw_gym3),
        ("CoinRunEnv (gymnasium)", 1, gymnasium_env),
        ("CoinRunVecEnv, 1 env", 1, vec_env),
        ("raw gym3, 16 envs", 16, raw_gym3),
        ("raw gym3, 16 one-level envs", 16, raw_gym3_list),
        ("CoinRunVecEnv, 16 envs", 16, vec_env),
    ]
    CoinRunVecEnv([0]).close()  # load procgen's assets before timing
    rng = np.random.default_rng(0)
    actions = {n: rng.integers(15, size=(steps // n, n)) for n in {n for _, n, _ in configs}}
    speeds: list[list[Speed]] = [[] for _ in configs]
    for _ in range(repeats):
        for runs, (_, n, bench) in zip(speeds, configs):
            runs.append(bench(n, actions[n], num_threads))
    print(f"steps/s, median of {repeats} runs of {steps} env steps, num_threads={num_threads}")
    print(f"{'':30s} {'wall':>9s} {'CPU':>9s}")
    for (label, _, _), runs in zip(configs, speeds):
        wall = statistics.median(w for w, _ in runs)
        cpu = statistics.median(c for _, c in runs)
        print(f"{label:30s} {wall:9,.0f} {cpu:9,.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("env", "jobs", "all"), default="all")
    parser.add_argument("--steps", type=int, default=10000, help="env part: env steps per run")
    parser.add_argument("--calls", type=int, default=20, help="jobs part: calls of each part per run")
    parser.add_argument("--repeats", type=int, default=5, help="runs per configuration (the median is reported)")
    parser.add_argument("--num-threads", type=int, default=0, help="env part: gym3 worker threads (0: the calling "
                                                                    "thread)")
    parser.add_argument("--scale", default="small", help="jobs part: the coinrun config block")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.part in ("env", "all"):
        env_part(args.steps, args.repeats, args.num_threads)
    if args.part in ("jobs", "all"):
        jobs_part(args.scale, args.seed, args.calls, args.repeats)


if __name__ == "__main__":
    main()
