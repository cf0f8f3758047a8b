"""Time of one meta-gradient (eq. 8 inside eq. 9, forward and backward) in both forms MetaDQN offers, ``loop`` (the
reference) and ``vmap`` (the default), per network, against a plain TD-loss gradient on the same transitions.

    python benchmarks/meta_gradient_forms.py                    # the three networks, second and first order
    python benchmarks/meta_gradient_forms.py --network maze --repeats 50

The networks are MetaDQN's defaults: the CartPole MLP (two hidden layers of 32), the GridMazes ``MazeCNN`` and
``NatureCNN`` on 64x64x3 frames (CoinRun's size). Batches are random, ``--tasks`` tasks of ``--batch-size``
transitions for the inner step and as many for the outer loss. Each time is the median over ``--repeats`` calls,
after two warm-up calls; ``maxdiff`` is the largest difference of the meta-gradient from the loop form's.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.meta_dqn.maml import TDBatch, stack_batches, td_loss
from sb3_metashape.meta_dqn.meta_dqn import META_LOSSES
from sb3_metashape.meta_dqn.policies import CnnPolicy, MD3QNetwork, MlpPolicy
from sb3_metashape.tasks import CartPoles, GridMazes


#: per network: the observations its q_net sees (channel-first frames, as SB3 transposes them), the number of
#: actions, and the policy with its kwargs, as MetaDQN builds them
NETWORKS = {
    "mlp": (spaces.Box(-np.inf, np.inf, (4,), np.float32), 2, MlpPolicy, CartPoles.policy_kwargs),
    "maze": (spaces.Box(0, 255, (3, 8, 8), np.uint8), 4, CnnPolicy, GridMazes.policy_kwargs),
    "nature": (spaces.Box(0, 255, (3, 64, 64), np.uint8), 15, CnnPolicy, {}),  # CoinRun's frames and actions
}


def network(name: str) -> MD3QNetwork:
    space, n_actions, policy, kwargs = NETWORKS[name]
    return policy(space, spaces.Discrete(n_actions), lambda _: 1e-3, **kwargs).q_net


def random_batches(net: MD3QNetwork, n: int, size: int, generator: th.Generator) -> list[TDBatch]:
    shape, n_actions = net.observation_space.shape, int(net.action_space.n)
    if net.observation_space.dtype == np.uint8:
        observations = th.randint(0, 256, (n, size, *shape), generator=generator, dtype=th.uint8)
    else:
        observations = th.randn(n, size, *shape, generator=generator)
    actions = th.randint(0, n_actions, (n, size), generator=generator)
    targets = th.randn(n, size, generator=generator)
    return [TDBatch(observations[i], actions[i], targets[i]) for i in range(n)]


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    for _ in range(2):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--network", choices=[*NETWORKS, "all"], default="all")
    parser.add_argument("--tasks", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    set_torch_threads()
    th.manual_seed(0)
    print(f"{args.tasks} tasks x {args.batch_size} transitions (inner) + as many (outer); median of {args.repeats}")
    for name in NETWORKS if args.network == "all" else [args.network]:
        net = network(name)
        params = dict(net.named_parameters())
        batches = random_batches(net, 2 * args.tasks, args.batch_size, th.Generator().manual_seed(1))
        inner, outer = batches[: args.tasks], batches[args.tasks:]
        repeats = max(3, args.repeats // 10) if name == "nature" else args.repeats
        plain = TDBatch(*(th.cat(parts) for parts in zip(*batches)))

        def plain_gradient() -> object:
            return th.autograd.grad(td_loss(net(plain.observations), plain.actions, plain.targets), list(params.values()))

        print(f"{name:<7} plain TD gradient on the same {len(plain.actions)} transitions: "
              f"{median_ms(plain_gradient, repeats):8.2f} ms")
        for first_order in (False, True):
            reference = None
            for form in ("loop", "vmap"):
                arguments = (inner, outer) if form == "loop" else (stack_batches(inner), stack_batches(outer))

                def meta_gradient() -> tuple[th.Tensor, ...]:
                    loss, _ = META_LOSSES[form](net, params, *arguments, 0.01, first_order)
                    return th.autograd.grad(loss, list(params.values()))

                grads = meta_gradient()
                reference = grads if reference is None else reference
                maxdiff = max((a - b).abs().max().item() for a, b in zip(grads, reference))
                order = "first" if first_order else "second"
                print(f"{name:<7} {order:<6} order {form:<8} {median_ms(meta_gradient, repeats):8.2f} ms"
                      f"   maxdiff {maxdiff:.1e}")


if __name__ == "__main__":
    main()
