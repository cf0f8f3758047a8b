"""How far one inner step (eq. 8) moves a meta-trained MD3QN: is theta a value function, or a point one overshooting
step away from one?

For each meta-trained model (a ``MetaDQN`` zip, e.g. a tuning candidate's) and each of ``--tasks`` of its seed's
meta-training tasks, the script collects transitions with the model's greedy policy (epsilon 0.05), builds two
batches of 1-step double-DQN targets from the model's own online and target networks, takes eq. 8's inner step on
the first with the model's alpha, and reports, median over tasks:

- ``gain``: ``2 alpha ||mean_i grad_theta Q_theta(s_i, a_i)||^2``, what the inner step does to a TD error that is the
  same on every row of the batch (an offset of Q): it moves Q by ``gain`` times that error. Above 1 the step
  overshoots; above 2 it makes the offset larger than it was;
- the rms TD error of theta and of phi (after the step) on the second batch, and theta's mean Q there.

    python benchmarks/maml_inner_step.py --model "alpha 0.01" 0 docs/results/.../seed0/meta/ours/model.zip \\
        --report docs/results/maml_inner_step

Writes ``README.md`` in ``--report`` (the table, with this command); prints the table otherwise.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np
import torch as th
from torch.func import functional_call

from sb3_metashape.common.files import atomic_write_text
from sb3_metashape.experiments.config import load_config
from sb3_metashape.experiments.domains import get_domain
from sb3_metashape.meta_dqn import MetaDQN
from sb3_metashape.meta_dqn.maml import TDBatch, inner_step


def collect(model: MetaDQN, env, n: int, epsilon: float, rng: np.random.Generator) -> list[tuple]:
    """``n`` transitions ``(s, a, r, s', terminated)`` of the model's epsilon-greedy policy."""
    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    rows = []
    while len(rows) < n:
        with th.no_grad():
            greedy = int(model.q_net(th.as_tensor(obs[None], dtype=th.float32))[0].argmax())
        action = int(rng.integers(env.action_space.n)) if rng.random() < epsilon else greedy
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, reward, next_obs, float(terminated)))
        obs = env.reset()[0] if terminated or truncated else next_obs
    return rows


def td_batch(model: MetaDQN, rows: list[tuple]) -> TDBatch:
    """1-step double-DQN targets of the model's online (argmax) and target (value) networks."""
    obs, actions, rewards, next_obs, dones = (th.as_tensor(np.array(part), dtype=th.float32) for part in zip(*rows))
    with th.no_grad():
        greedy = model.q_net(next_obs).argmax(dim=-1, keepdim=True)
        targets = rewards + model.gamma * (1.0 - dones) * model.q_net_target(next_obs).gather(-1, greedy).squeeze(-1)
    return TDBatch(obs, actions.long(), targets)


def measure(model: MetaDQN, batches: tuple[TDBatch, TDBatch]) -> dict[str, float]:
    """Gain on a Q offset, and theta's and phi's TD errors on the second batch after the step on the first."""
    first, second = batches
    params = dict(model.q_net.named_parameters())
    phi, _ = inner_step(model.q_net, params, first, model.inner_learning_rate, first_order=True)  # eq. 8

    def chosen(q: th.Tensor) -> th.Tensor:
        return q.gather(-1, first.actions[:, None]).squeeze(-1)

    gradient = th.autograd.grad(chosen(model.q_net(first.observations)).mean(), list(params.values()))
    with th.no_grad():
        q_theta = model.q_net(second.observations).gather(-1, second.actions[:, None]).squeeze(-1)
        q_phi = functional_call(model.q_net, phi, (second.observations,)).gather(-1, second.actions[:, None]).squeeze(-1)
    return {
        "gain": 2 * model.inner_learning_rate * float(sum((g * g).sum() for g in gradient)),
        "td_rms_theta": float((second.targets - q_theta).square().mean().sqrt()),
        "td_rms_phi": float((second.targets - q_phi).square().mean().sqrt()),
        "mean_q_theta": float(q_theta.mean()),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", nargs=3, action="append", required=True, metavar=("LABEL", "SEED", "PATH"),
                        help="a meta-trained MetaDQN zip, its seed (whose split gives the tasks) and a label")
    parser.add_argument("--domain", default="cartpoles")
    parser.add_argument("--scale", default="paper")
    parser.add_argument("--tasks", type=int, default=8, help="meta-training tasks per model")
    parser.add_argument("--batch-size", type=int, default=32, help="rows per batch (the meta batch's)")
    parser.add_argument("--report", type=Path, help="folder for README.md")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    config = load_config(args.domain, args.scale)
    distribution = get_domain(args.domain).make_distribution(config.get("distribution"))
    lines = ["| model | seed | alpha | gain on a Q offset | TD rms, theta | TD rms, phi | mean Q, theta |",
             "|---|---|---|---|---|---|---|"]
    for label, seed, path in args.model:
        model = MetaDQN.load(path, device="cpu")
        train, _ = distribution.split(config["split"]["n_train"], config["split"]["n_test"], seed=int(seed))
        rng = np.random.default_rng(int(seed))
        rows = []
        for task in list(train)[: args.tasks]:
            transitions = collect(model, task.make_env(), 2 * args.batch_size, 0.05, rng)
            rows.append(measure(model, (td_batch(model, transitions[0::2]), td_batch(model, transitions[1::2]))))
        median = {key: float(np.median([row[key] for row in rows])) for key in rows[0]}
        lines.append(f"| {label} | {seed} | {model.inner_learning_rate:g} | {median['gain']:.2f} | "
                     f"{median['td_rms_theta']:.2f} | {median['td_rms_phi']:.2f} | {median['mean_q_theta']:.1f} |")
    table = "\n".join(lines)
    if args.report is None:
        print(table)
        return
    command = shlex.join(["python", "benchmarks/maml_inner_step.py", *(argv if argv is not None else sys.argv[1:])])
    atomic_write_text(args.report / "README.md", "\n".join([
        "# One inner step of a meta-trained MD3QN", "", f"Produced by `{command}`.", "",
        "Median over each model's first meta-training tasks (no test task); 1-step double-DQN targets of the "
        "model's own networks on its greedy policy's transitions (epsilon 0.05); see the script's docstring.", "",
        table, ""]))


if __name__ == "__main__":
    main()
