"""PEARL or MQL with MD3QN on CartPoles: meta-train, then meta-test on unseen tasks with the method's own agent and
with OURS + the method (Algorithm 2 on the context-conditioned network), with the data collection of the runner's
CartPoles agent (one update per 4 env steps).

    python examples/context_cartpoles.py                   # PEARL; a few minutes on 2 CPU cores
    python examples/context_cartpoles.py --method mql
    python examples/context_cartpoles.py --meta-timesteps 100000

PEARL's agent infers z from the new task's transitions and trains on PEARL's loss; MQL's reads z from the GRU over
its recent history and trains on the new task's data plus the reweighted meta-training data, with MQL's proximal
term. Prints the greedy return of each agent on each unseen task before and after meta-testing.
"""

from __future__ import annotations

from before_after import parse_args, print_before_after
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.context import MQLDQN, PEARLDQN
from sb3_metashape.meta_test import MQLAdaptiveShapingDQN, MQLMetaTestDQN, PEARLAdaptiveShapingDQN, PEARLMetaTestDQN
from sb3_metashape.meta_test.base import MetaTestDQN
from sb3_metashape.tasks import CartPoles, Task

METHODS = {"pearl": (PEARLDQN, PEARLMetaTestDQN, PEARLAdaptiveShapingDQN, ("PEARL", "OURS + PEARL")),
           "mql": (MQLDQN, MQLMetaTestDQN, MQLAdaptiveShapingDQN, ("MQL", "OURS + MQL"))}


def main() -> None:
    args = parse_args(__doc__, "runs/context_example", methods=list(METHODS))
    set_torch_threads()
    meta_class, own_agent, ours_agent, names = METHODS[args.method]

    train, test = CartPoles(max_episode_steps=200).split(50, args.n_test_tasks, seed=args.seed)
    meta = meta_class("MlpPolicy", train, steps_per_task=100, gradient_steps=25, buffer_size=5000,
                      target_update_interval=1000, seed=args.seed)
    meta.learn(args.meta_timesteps, progress_bar=True)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"{args.method}.zip"
    meta.save(path)

    def agents(task: Task) -> list[MetaTestDQN]:
        built = [cls.from_meta(path, task.make_env(), learning_starts=200, train_freq=4, target_update_interval=1000,
                               seed=args.seed) for cls in (own_agent, ours_agent)]
        for agent in built:
            agent.infer_task_variable()  # before any data: z of the prior (PEARL) or of an empty history (MQL)
        return built

    print_before_after(test, names, agents, args.test_timesteps, args.seed)


if __name__ == "__main__":
    main()
