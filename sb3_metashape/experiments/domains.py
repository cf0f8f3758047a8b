"""The paper's domains as the experiments see them: which tasks, which network, which stock agent."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
from stable_baselines3 import DDPG, DQN
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_metashape.tasks import CartPoles, ContinuousCartPoles, GridMazes, TaskSampler

__all__ = ["Domain", "DOMAINS", "get_domain"]


@dataclass(frozen=True)
class Domain:
    """A domain of the experiments.

    :param name: CLI name
    :param distribution: the task distribution of meta-training (and, unless ``test_distribution``, meta-testing)
    :param policy: MD3QN policy alias of meta-training
    :param shaping_agent: the stock SB3 agent of the shaping-only case, built with the arguments of ``test.agent``
    :param agent_uses_md3qn_network: whether the shaping agent gets the meta-trained network's architecture (the
        distribution's ``policy_kwargs``: DQN-style agents); ``False`` for agents with networks of their own kind
        (DDPG's actor and critic keep SB3's defaults)
    :param test_distribution: tasks of meta-testing when they differ (continuous CartPoles: other actions)
    :param has_optimal_values: whether the true V* is known (GridMazes: oracle shaping, Figure 2)
    :param cases: the meta-testing cases this domain supports
    """

    name: str
    distribution: type[TaskSampler]
    policy: str
    shaping_agent: type[OffPolicyAlgorithm]
    agent_uses_md3qn_network: bool = True
    test_distribution: type[TaskSampler] | None = None
    has_optimal_values: bool = False
    cases: tuple[str, ...] = ("shaping", "adaptation")

    def make_distribution(self, kwargs: dict[str, Any] | None = None) -> TaskSampler:
        """The meta-training distribution."""
        return self.distribution(**(kwargs or {}))

    def make_test_env(self, task_index: int, kwargs: dict[str, Any] | None = None) -> gym.Env:
        """The meta-test env of task ``task_index`` (of the test distribution)."""
        distribution = (self.test_distribution or self.distribution)(**(kwargs or {}))
        return distribution.task(task_index).make_env()


DOMAINS: dict[str, Domain] = {
    "cartpoles": Domain("cartpoles", CartPoles, "MlpPolicy", DQN),
    "cartpoles-continuous": Domain("cartpoles-continuous", CartPoles, "MlpPolicy", DDPG,
                                   agent_uses_md3qn_network=False, test_distribution=ContinuousCartPoles,
                                   cases=("shaping",)),
    "mazes": Domain("mazes", GridMazes, "CnnPolicy", DQN, has_optimal_values=True),
}


def _coinrun() -> Domain:
    from sb3_metashape.tasks.coinrun import CoinRunLevels

    return Domain("coinrun", CoinRunLevels, "CnnPolicy", DQN)


def get_domain(name: str) -> Domain:
    """The domain called ``name`` (``cartpoles``, ``cartpoles-continuous``, ``mazes``, ``coinrun``)."""
    if name == "coinrun":
        return _coinrun()
    if name not in DOMAINS:
        raise ValueError(f"unknown domain {name!r}; choose from {sorted([*DOMAINS, 'coinrun'])}")
    return DOMAINS[name]
