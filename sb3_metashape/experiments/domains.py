"""The paper's domains as the experiments see them: which tasks, which network, which stock agent.

:data:`DOMAIN_NAMES` is the one list of domains: the command line's choices, the packaged config files
(``configs/<name>.yaml``) and :func:`get_domain` read it. A domain's task sampler and agent are imported when the
domain is built, so that only CoinRun needs procgen and only MiniGrid needs minigrid.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import gymnasium as gym
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    from sb3_metashape.tasks import TaskSampler

__all__ = ["CASES", "Context", "Domain", "DOMAIN_NAMES", "get_domain"]

#: the meta-testing cases: shaping only (a potential for a stock agent) or adaptation (an agent that starts from theta)
CASES = ("shaping", "adaptation")


@dataclass(frozen=True)
class Domain:
    """A domain of the experiments.

    :param name: CLI name
    :param distribution: the task distribution of meta-training (and, unless ``test_distribution``, meta-testing):
        a sampler class, or a function of the config's ``distribution`` keywords that returns a sampler
    :param policy: MD3QN policy alias of meta-training
    :param shaping_agent: the stock SB3 agent of the shaping-only case, built with the arguments of ``test.agent``
    :param agent_uses_md3qn_network: whether the shaping agent gets the meta-trained network's architecture (the
        distribution's ``policy_kwargs``: DQN-style agents); ``False`` for agents with networks of their own kind
        (DDPG's actor and critic keep SB3's defaults)
    :param test_distribution: tasks of meta-testing when they differ (continuous CartPoles: other actions)
    :param has_optimal_values: whether the true V* is known (GridMazes: oracle shaping, Figure 2)
    :param cases: the meta-testing cases this domain supports
    :param meta_trains_as: the domain whose meta-training jobs this one's are, where the two meta-train alike
        (continuous CartPoles: the discrete CartPoles'), so that sweeps of both with one ``--meta-out`` meta-train
        once; ``None``: its own
    """

    name: str
    distribution: Callable[..., TaskSampler]
    policy: str
    shaping_agent: type[OffPolicyAlgorithm]
    agent_uses_md3qn_network: bool = True
    test_distribution: type[TaskSampler] | None = None
    has_optimal_values: bool = False
    cases: tuple[str, ...] = CASES
    meta_trains_as: str | None = None

    @property
    def meta_training_name(self) -> str:
        """The domain name of this domain's meta-train jobs (in their keys and records)."""
        return self.meta_trains_as or self.name

    def make_distribution(self, kwargs: dict[str, Any] | None = None) -> TaskSampler:
        """The meta-training distribution."""
        return self.distribution(**(kwargs or {}))

    def make_test_env(self, task_index: int, kwargs: dict[str, Any] | None = None) -> gym.Env:
        """The meta-test env of task ``task_index`` (of the test distribution)."""
        distribution = (self.test_distribution or self.distribution)(**(kwargs or {}))
        return distribution.task(task_index).make_env()

    def context(self, config: dict[str, Any], seed: int) -> Context:
        """What a method runs with on this domain: ``config``, ``seed`` and the distribution of ``config``."""
        return Context(self, config, seed, self.make_distribution(config.get("distribution")))


@dataclass(frozen=True)
class Context:
    """What a method needs to know about the job: the domain, its config, the seed, the distribution.

    Built by :meth:`Domain.context`.
    """

    domain: Domain
    config: dict[str, Any]
    seed: int
    distribution: TaskSampler


def _cartpoles() -> Domain:
    from stable_baselines3 import DQN

    from sb3_metashape.tasks import CartPoles

    return Domain("cartpoles", CartPoles, "MlpPolicy", DQN)


def _cartpoles_continuous() -> Domain:
    from stable_baselines3 import DDPG

    from sb3_metashape.tasks import CartPoles, ContinuousCartPoles

    return Domain("cartpoles-continuous", CartPoles, "MlpPolicy", DDPG, agent_uses_md3qn_network=False,
                  test_distribution=ContinuousCartPoles, cases=("shaping",), meta_trains_as="cartpoles")


def _mazes() -> Domain:
    from stable_baselines3 import DQN

    from sb3_metashape.tasks import GridMazes

    return Domain("mazes", GridMazes, "CnnPolicy", DQN, has_optimal_values=True)


def _coinrun() -> Domain:
    from stable_baselines3 import DQN

    from sb3_metashape.tasks.coinrun import CoinRunLevels

    return Domain("coinrun", CoinRunLevels, "CnnPolicy", DQN)


def _minigrid() -> Domain:
    from stable_baselines3 import DQN

    from sb3_metashape.tasks.minigrid import minigrid_layouts

    return Domain("minigrid", minigrid_layouts, "CnnPolicy", DQN)


_BUILDERS: dict[str, Callable[[], Domain]] = {
    "cartpoles": _cartpoles,
    "cartpoles-continuous": _cartpoles_continuous,
    "mazes": _mazes,
    "coinrun": _coinrun,
    "minigrid": _minigrid,
}

#: every domain: the paper's, in its order, then MiniGrid (a third-party family, not in the paper)
DOMAIN_NAMES: tuple[str, ...] = tuple(_BUILDERS)


@cache
def get_domain(name: str) -> Domain:
    """The domain called ``name`` (one of :data:`DOMAIN_NAMES`).

    :raises ValueError: an unknown name
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown domain {name!r}; choose from {list(DOMAIN_NAMES)}")
    return _BUILDERS[name]()
