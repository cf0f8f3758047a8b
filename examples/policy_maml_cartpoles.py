"""POLICY-BASED MAML (MAML-RL) on CartPoles: meta-train, then policy-gradient steps on unseen tasks from theta and
from a random init, with the data collection of the runner's CartPoles agent (one update per 4 env steps) and its
meta-test step size (``test.method_agents.policy_maml`` of the CartPoles ``small`` config, chosen by
``sb3-metashape tune --method policy_maml``).

    python examples/policy_maml_cartpoles.py                     # a few minutes on 2 CPU cores
    python examples/policy_maml_cartpoles.py --meta-timesteps 400000

Prints the greedy return of each agent on each unseen task before and after meta-testing.
"""

from __future__ import annotations

from before_after import parse_args, print_before_after
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.experiments.config import load_config
from sb3_metashape.meta_test import PolicyGradient
from sb3_metashape.policy_maml import PolicyMAML
from sb3_metashape.tasks import CartPoles


def main() -> None:
    args = parse_args(__doc__, "runs/policy_maml_example")
    set_torch_threads()

    train, test = CartPoles(max_episode_steps=200).split(50, args.n_test_tasks, seed=args.seed)
    meta = PolicyMAML("MlpPolicy", train, steps_per_task=100, gradient_steps=25, seed=args.seed)
    meta.learn(args.meta_timesteps, progress_bar=True)
    args.out.mkdir(parents=True, exist_ok=True)
    meta.save(args.out / "policy_maml.zip")

    step_size = load_config("cartpoles", "small")["test"]["method_agents"]["policy_maml"]["learning_rate"]
    print_before_after(test, ("random init", "from theta"), lambda task: (
        PolicyGradient("MlpPolicy", task.make_env(), learning_rate=step_size, n_steps=4, learning_starts=200,
                       policy_kwargs=dict(meta.policy_kwargs), seed=args.seed),
        PolicyGradient.from_meta(args.out / "policy_maml.zip", task.make_env(), learning_rate=step_size, n_steps=4,
                                 learning_starts=200, seed=args.seed),
    ), args.test_timesteps, args.seed)


if __name__ == "__main__":
    main()
