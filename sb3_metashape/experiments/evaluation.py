"""Meta-testing one method on one task: learn for a fixed number of gradient steps and evaluate the ORIGINAL
(unshaped) return at fixed gradient-step checkpoints, with the same data collection per step for every method."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

from sb3_metashape.experiments.domains import Context
from sb3_metashape.experiments.methods import Method, method_agent_kwargs, policy_kwargs
from sb3_metashape.lirpg import IntrinsicRewardWrapper
from sb3_metashape.shaping.wrappers import PotentialShapingWrapper

__all__ = ["GradientStepEvaluation", "gaussian_action_noise", "make_agent", "meta_test"]


def gaussian_action_noise(action_space: gym.spaces.Space, std: float) -> NormalActionNoise:
    """SB3's ``NormalActionNoise`` with standard deviation ``std`` on every action (``test.agent.action_noise``).

    :param action_space: the env's actions (a ``Box``)
    :param std: the noise's standard deviation, in action units
    :raises ValueError: actions that are not a ``Box``, or a negative ``std``
    """
    if not isinstance(action_space, gym.spaces.Box):
        raise ValueError(f"test.agent.action_noise needs continuous (Box) actions, not {action_space}")
    if not std >= 0:
        raise ValueError(f"test.agent.action_noise must be a standard deviation >= 0, not {std}")
    shape = action_space.shape
    return NormalActionNoise(np.zeros(shape), np.full(shape, float(std)))


class GradientStepEvaluation(BaseCallback):
    """Evaluate the greedy policy on the raw env at fixed numbers of gradient steps; stop after the last one.

    With discrete actions it also records, per evaluation, the share of the evaluation's steps that took its most
    frequent action (``top_action_share``: 1.0 is a policy that takes one action whatever the state).

    :param eval_env: the unshaped env of the task
    :param checkpoints: gradient-step counts (ascending) at which to evaluate
    :param n_eval_episodes: episodes per evaluation
    """

    def __init__(self, eval_env: gym.Env, checkpoints: list[int], n_eval_episodes: int) -> None:
        super().__init__()
        self.eval_env = eval_env
        self.checkpoints = checkpoints
        self.n_eval_episodes = n_eval_episodes
        self.returns: list[float] = []
        self.env_steps: list[int] = []
        discrete = isinstance(eval_env.action_space, gym.spaces.Discrete)
        self.top_action_share: list[float] | None = [] if discrete else None
        self.start_updates = 0

    @property
    def updates(self) -> int:
        """Gradient steps taken in this run (a reloaded agent may carry a count from before)."""
        return int(self.model._n_updates) - self.start_updates

    def _evaluate_due(self) -> None:
        while len(self.returns) < len(self.checkpoints) and self.updates >= self.checkpoints[len(self.returns)]:
            counts: Counter[int] = Counter()

            def count(local: dict[str, Any], _: dict[str, Any]) -> None:  # after each env's step
                counts[int(local["actions"][local["i"]])] += 1

            mean, _ = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.n_eval_episodes,
                                      deterministic=True, warn=False,
                                      callback=count if self.top_action_share is not None else None)
            self.returns.append(float(mean))
            self.env_steps.append(int(self.model.num_timesteps))
            if self.top_action_share is not None:
                self.top_action_share.append(round(max(counts.values()) / sum(counts.values()), 6))

    def _on_training_start(self) -> None:
        self.start_updates = int(self.model._n_updates)
        self._evaluate_due()

    def _on_step(self) -> bool:
        self._evaluate_due()
        return len(self.returns) < len(self.checkpoints)


def make_agent(method: Method, ctx: Context, case: str, task_index: int, folder: Path | None) -> BaseAlgorithm:
    """The agent that ``method`` meta-tests with on task ``task_index`` in ``case``.

    In the shaping case it is the domain's stock agent with the arguments of ``test.agent`` and, over them, the
    method's own ``test.shaping_agents.<method>`` (``action_noise``: the standard deviation of
    :func:`gaussian_action_noise`), and the meta-trained network's architecture unless ``test.shaping_network``
    (``{policy, policy_kwargs}``) names another: shaping only takes any agent, while the prior stays the meta-trained
    ``V_theta``.
    """
    env = ctx.domain.make_test_env(task_index, ctx.config.get("distribution"))
    if case == "adaptation":
        assert method.adapt is not None, f"{method.name} has no adaptation case"
        return method.adapt(ctx, folder, env, method_agent_kwargs(ctx.config, method.name))
    if method.potential is not None:
        potential, gamma = method.potential(ctx, folder, ctx.distribution.task(task_index))
        env = PotentialShapingWrapper(env, potential, gamma)
    if method.reward is not None:  # a learned reward in place of the task's (LIRPG-META)
        env = IntrinsicRewardWrapper(env, method.reward(ctx, folder, ctx.distribution.task(task_index)))
    kwargs: dict[str, Any] = {**ctx.config["test"]["agent"], **method_agent_kwargs(ctx.config, method.name, case)}
    if "action_noise" in kwargs:  # the config gives the std of Gaussian exploration noise (DDPG)
        kwargs["action_noise"] = gaussian_action_noise(env.action_space, kwargs["action_noise"])
    network = ctx.config["test"].get("shaping_network")  # the stock agent's own network, e.g. an MLP on maze frames
    if network is not None:
        policy, kwargs["policy_kwargs"] = network["policy"], dict(network.get("policy_kwargs", {}))
    else:  # a copy, never the config's own dict: SB3's agents write into their policy_kwargs (DDPG: n_critics)
        kwargs["policy_kwargs"] = (policy_kwargs(ctx) if ctx.domain.agent_uses_md3qn_network
                                   else dict(kwargs.get("policy_kwargs", {})))
        policy = "CnnPolicy" if ctx.domain.policy == "CnnPolicy" else "MlpPolicy"
    return ctx.domain.shaping_agent(policy, env, gamma=ctx.distribution.gamma, seed=ctx.seed, device="cpu", **kwargs)


def checkpoints(config: dict[str, Any]) -> list[int]:
    """The gradient-step counts at which meta-testing evaluates (``0, eval_interval, ..., total_gradient_steps``)."""
    test = config["test"]
    return list(range(0, test["total_gradient_steps"] + 1, test["eval_interval"]))


def meta_test(method: Method, ctx: Context, case: str, task_index: int, folder: Path | None) -> dict[str, Any]:
    """Learn task ``task_index`` and return the learning curve on the original return.

    The curve has one point per ``test.eval_interval`` gradient steps up to ``test.total_gradient_steps`` (with
    discrete actions also the greedy policy's ``top_action_share``, :class:`GradientStepEvaluation`); the result
    records the gradient steps and env interactions actually used.
    """
    test = ctx.config["test"]
    agent = make_agent(method, ctx, case, task_index, folder)
    steps = checkpoints(ctx.config)
    eval_env = Monitor(ctx.domain.make_test_env(task_index, ctx.config.get("distribution")))
    eval_env.reset(seed=ctx.seed + 10_000)
    callback = GradientStepEvaluation(eval_env, steps, test["n_eval_episodes"])
    if isinstance(agent, OnPolicyAlgorithm):  # a policy-gradient step per rollout of n_steps
        per_update = agent.n_steps
    else:
        per_update = agent.train_freq.frequency / max(agent.gradient_steps, 1)
    budget = int(agent.learning_starts + (test["total_gradient_steps"] + 1) * per_update * agent.n_envs + 1)
    agent.learn(budget, callback=callback)
    curve = {"gradient_steps": steps[: len(callback.returns)], "returns": callback.returns,
             "env_steps_at": callback.env_steps}
    if callback.top_action_share is not None:
        curve["top_action_share"] = callback.top_action_share
    return {**curve, "updates": callback.updates, "env_steps": int(agent.num_timesteps)}
