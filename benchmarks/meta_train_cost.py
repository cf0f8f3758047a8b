"""What one meta-training job of each method costs at a domain's scale, from a short measured run: the CPU time
per 1000 env steps after a warm-up, and that rate times the scale's ``meta.total_timesteps``. Use it to size a
sweep's shards before a long run.

    python benchmarks/meta_train_cost.py --domain mazes --scale paper --methods ours lirpg_meta
    python benchmarks/meta_train_cost.py --domain cartpoles --scale paper --methods ours pearl --steps 10000 --repeats 3

Each method builds its model as the sweep's meta-train job does (the config's seed-0 split, one torch thread), runs
``--warmup`` env steps, then times ``--steps`` more. Repeats run the methods interleaved, so background load on a
shared machine hits them alike; the fastest repeat is the least disturbed. CPU time rather than wall time, so that
other processes on the cores change the numbers little.
"""

from __future__ import annotations

import argparse
import time

import torch

from sb3_metashape.experiments.config import load_config
from sb3_metashape.experiments.domains import get_domain
from sb3_metashape.experiments.methods import get_method


def measure(domain: str, scale: str, method: str, warmup: int, steps: int) -> float:
    """CPU seconds per 1000 env steps of ``method``'s meta-training on ``domain`` at ``scale``, after ``warmup``.

    :param domain: domain name, e.g. ``"mazes"``
    :param scale: config scale, e.g. ``"paper"``
    :param method: a meta-trained method of the registry
    :param warmup: env steps run before the timed part (replay buffers fill, learning starts)
    :param steps: env steps timed
    """
    build = getattr(get_method(method).meta_train, "model", None)
    if build is None:
        raise ValueError(f"{method!r} has no meta-training model to time here: it does not meta-train, or its "
                         "meta-training is one function (time its sweep job instead)")
    ctx = get_domain(domain).context(load_config(domain, scale), seed=0)
    split = ctx.config["split"]
    train, _ = ctx.distribution.split(split["n_train"], split["n_test"], seed=0)
    model = build(ctx, train)
    model.learn(warmup)
    start, before = time.process_time(), model.num_timesteps
    model.learn(steps, reset_num_timesteps=False)
    return (time.process_time() - start) / (model.num_timesteps - before) * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domain", default="mazes")
    parser.add_argument("--scale", default="paper")
    parser.add_argument("--methods", nargs="+", default=["ours", "lirpg_meta"])
    parser.add_argument("--warmup", type=int, default=5000, help="env steps before the timed part")
    parser.add_argument("--steps", type=int, default=5000, help="env steps timed")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    total = load_config(args.domain, args.scale)["meta"]["total_timesteps"]
    rates: dict[str, list[float]] = {m: [] for m in args.methods}
    for _ in range(args.repeats):
        for method in args.methods:
            rates[method].append(measure(args.domain, args.scale, method, args.warmup, args.steps))
    print(f"{args.domain} ({args.scale}): {total} env steps per meta-training; fastest of {args.repeats} repeats")
    print("| method | CPU s per 1000 env steps | CPU h per meta-training |")
    print("|---|---|---|")
    for method, values in rates.items():
        best = min(values)
        print(f"| {method} | {best:.2f} | {best * total / 1000 / 3600:.2f} |")


if __name__ == "__main__":
    main()
