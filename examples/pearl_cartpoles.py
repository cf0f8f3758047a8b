"""PEARL with MD3QN on CartPoles: meta-train, then meta-test on unseen tasks with PEARL's agent (z inferred from
the task's own transitions, PEARL's loss) and with OURS + PEARL (Algorithm 2 on the context-conditioned network),
with the data collection of the runner's CartPoles agent (one update per 4 env steps).

    python examples/pearl_cartpoles.py                     # a few minutes on 2 CPU cores
    python examples/pearl_cartpoles.py --meta-timesteps 100000

Prints the greedy return of each agent on each unseen task before and after meta-testing.
"""

from __future__ import annotations

from before_after import parse_args, print_before_after
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.context import PEARLDQN
from sb3_metashape.meta_test import PEARLAdaptiveShapingDQN, PEARLMetaTestDQN
from sb3_metashape.tasks import CartPoles, Task


def main() -> None:
    args = parse_args(__doc__, "runs/pearl_example")
    set_torch_threads()

    train, test = CartPoles(max_episode_steps=200).split(50, args.n_test_tasks, seed=args.seed)
    meta = PEARLDQN("MlpPolicy", train, steps_per_task=100, gradient_steps=25, buffer_size=5000,
                    target_update_interval=1000, seed=args.seed)
    meta.learn(args.meta_timesteps, progress_bar=True)
    args.out.mkdir(parents=True, exist_ok=True)
    meta.save(args.out / "pearl.zip")

    def agents(task: Task) -> list[PEARLMetaTestDQN | PEARLAdaptiveShapingDQN]:
        built = [cls.from_meta(args.out / "pearl.zip", task.make_env(), learning_starts=200, train_freq=4,
                               target_update_interval=1000, seed=args.seed)
                 for cls in (PEARLMetaTestDQN, PEARLAdaptiveShapingDQN)]
        for agent in built:
            agent.infer_task_variable()  # before any data: z from the prior N(0, I)
        return built

    print_before_after(test, ("PEARL", "OURS + PEARL"), agents, args.test_timesteps, args.seed)


if __name__ == "__main__":
    main()
