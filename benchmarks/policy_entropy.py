"""How much the on-policy methods' meta-trained policies still explore: the mean entropy and the mean largest action
probability of theta (before any inner step), next to a fresh init of the same method and seed.

    python benchmarks/policy_entropy.py --domain mazes --scale small --seed 0 --meta-out runs/small/mazes-meta

The states are those that uniformly random actions visit in the first ``--n-tasks`` meta-training tasks of the
seed's split (``--steps`` each, from a reset seeded by the task's position). Reads the sweep's meta-trained models
(``<meta-out>/seed<k>/meta/<method>/model.zip``) of every on-policy adaptation method found there.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.utils import set_random_seed

from sb3_metashape.experiments.config import load_config
from sb3_metashape.experiments.domains import get_domain
from sb3_metashape.experiments.methods import MODEL_FILE, PolicyGradientMetaTraining
from sb3_metashape.policy_maml import NoRML, PolicyMAML
from sb3_metashape.policy_maml.policies import PolicyLogits
from sb3_metashape.tasks import TaskSet

METHODS = {"policy_maml": PolicyMAML, "norml": NoRML}


def random_action_states(train: TaskSet, n_steps: int, seed: int) -> np.ndarray:
    """The observations that uniformly random actions visit, ``n_steps`` in each task of ``train``."""
    rng = np.random.default_rng(seed)
    states = []
    for position, task in enumerate(train.tasks):
        env = task.make_env()
        observation, _ = env.reset(seed=seed + position)
        for _ in range(n_steps):
            states.append(observation)
            observation, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
            if terminated or truncated:
                observation, _ = env.reset()
    return np.array(states)


def exploration(model: PolicyMAML, states: np.ndarray) -> tuple[float, float]:
    """``(mean entropy, mean largest action probability)`` of ``model``'s policy on ``states``."""
    with th.no_grad():
        logits = PolicyLogits(model.policy)(model.policy.obs_to_tensor(states)[0])
    probabilities = th.softmax(logits, dim=-1)
    entropy = -(probabilities * th.log_softmax(logits, dim=-1)).sum(-1)
    return entropy.mean().item(), probabilities.max(-1).values.mean().item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domain", default="mazes")
    parser.add_argument("--scale", default="small")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--meta-out", required=True, help="the sweep's --meta-out")
    parser.add_argument("--n-tasks", type=int, default=20)
    parser.add_argument("--steps", type=int, default=10)
    args = parser.parse_args()

    config = load_config(args.domain, args.scale)
    ctx = get_domain(args.domain).context(config, seed=args.seed)
    split = config["split"]
    train, _ = ctx.distribution.split(split["n_train"], split["n_test"], seed=args.seed)
    train = TaskSet(ctx.distribution, train.tasks[:args.n_tasks], name="train")
    states = random_action_states(train, args.steps, args.seed)
    n_actions = ctx.distribution.task(0).make_env().action_space.n
    print(f"{len(states)} states; a uniform policy has entropy {math.log(n_actions):.2f} "
          f"and largest probability {1 / n_actions:.2f}")
    print("| method | theta | mean entropy | mean largest probability |\n|---|---|---|---|")
    found = {name: Path(args.meta_out) / f"seed{args.seed}" / "meta" / name / MODEL_FILE for name in METHODS}
    found = {name: path for name, path in found.items() if path.exists()}
    if not found:
        raise SystemExit(f"no meta-trained {' or '.join(METHODS)} model for seed {args.seed} under {args.meta_out}")
    for name, path in found.items():
        cls = METHODS[name]
        trained = cls.load(path, task_sampler=train, device="cpu")
        set_random_seed(args.seed)
        fresh = PolicyGradientMetaTraining(cls).model(ctx, train)
        for label, model in (("meta-trained", trained), ("fresh init", fresh)):
            entropy, largest = exploration(model, states)
            print(f"| {name} | {label} | {entropy:.2f} | {largest:.2f} |")


if __name__ == "__main__":
    main()
