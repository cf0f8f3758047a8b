"""The methods of the paper's section 5 (and the ORACLE limit) as one registry the runner reads.

A method says how it meta-trains (or that it does not) and how it meta-tests in each case: shaping only (a potential
for a stock SB3 agent) or adaptation (an agent that starts from the meta-trained network). Everything else
(collection, budgets, evaluation) is shared, so methods differ only where the method does.
"""

from __future__ import annotations

import inspect
import io
import random
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_metashape.common.files import atomic_write_bytes
from sb3_metashape.context import MQLDQN, PEARLDQN
from sb3_metashape.meta_test import (
    AdaptiveShapingDQN,
    MQLAdaptiveShapingDQN,
    MQLMetaTestDQN,
    PEARLAdaptiveShapingDQN,
    PEARLMetaTestDQN,
    PolicyGradient,
    VanillaMAMLDQN,
)
from sb3_metashape.experiments.domains import CASES, Context
from sb3_metashape.meta_dqn.meta_dqn import MetaDQN
from sb3_metashape.meta_test.base import MetaTestDQN
from sb3_metashape.meta_dqn.multitask_dqn import MultiTaskDQN
from sb3_metashape.meta_dqn.naive_averaging import NaiveAveragingDQN
from sb3_metashape.lirpg import IntrinsicReward, LIRPGMeta
from sb3_metashape.policy_maml import NoRML, PolicyMAML
from sb3_metashape.shaping.potentials import (
    OraclePotential,
    RandomNetworkPotential,
    RandomNoisePotential,
    ScaledPotential,
    euclidean_potential,
    manhattan_potential,
)
from sb3_metashape.shaping.prior import Prior
from sb3_metashape.rainbow import Rainbow
from sb3_metashape.shaping.wrappers import Potential
from sb3_metashape.tasks import Task, TaskSet
from sb3_metashape.tasks.meta_batch import MetaBatchVecEnv

__all__ = ["Adaptation", "Method", "MetaTrained", "METHODS", "MultiTaskMetaTraining", "SCALED_ORACLES",
           "OWN_AGENT_SECTIONS", "SHARED_META_SETTINGS", "method_meta_settings",
           "SHARED_AGENT_SETTINGS", "PolicyGradientMetaTraining", "agent_arguments", "get_method",
           "meta_test_agent_kwargs", "method_agent_kwargs", "policy_kwargs"]

MODEL_FILE = "model.zip"
#: a long meta-training's state while it runs (hidden: not an artifact of the job)
CHECKPOINT_FILE = ".checkpoint.pt"
PRIOR_FILE = "prior.pt"


@dataclass
class MetaTrained:
    """What a meta-training job leaves: a folder with the model (and the prior), and the counts it used."""

    folder: Path
    env_steps: int
    updates: int


MetaTrainFn = Callable[[Context, TaskSet, Path], MetaTrained]
PotentialFn = Callable[[Context, Path | None, Task], tuple[Potential, float]]
RewardFn = Callable[[Context, Path | None, Task], IntrinsicReward]
AdaptFn = Callable[[Context, Path | None, gym.Env, dict[str, Any]], BaseAlgorithm]


def agent_arguments(cls: type) -> set[str]:
    """The argument names of ``cls``'s constructors, over its base classes (SB3's pass theirs on with ``**kwargs``);
    not ``self`` nor the names of ``*args`` and ``**kwargs``."""
    return {name for klass in cls.__mro__ if "__init__" in vars(klass)
            for name, parameter in inspect.signature(klass.__init__).parameters.items()
            if name != "self" and parameter.kind not in (parameter.VAR_POSITIONAL, parameter.VAR_KEYWORD)}


@dataclass(frozen=True)
class Adaptation:
    """How an adaptation method builds its meta-test agent on a new task.

    :param agent: the agent's class: ``test.method_agents.<name>`` may set only arguments of its constructor
    :param build: ``(ctx, folder, env, own) -> agent``, ``own`` being the method's own agent arguments
    """

    agent: type[BaseAlgorithm]
    build: AdaptFn

    def __call__(self, ctx: Context, folder: Path | None, env: gym.Env, own: dict[str, Any]) -> BaseAlgorithm:
        return self.build(ctx, folder, env, own)


@dataclass(frozen=True)
class Method:
    """One method of the comparison.

    :param name: registry name
    :param meta_train: how it meta-trains (``None``: it does not)
    :param potential: shaping-only case: the potential for the stock agent (``None`` with ``"shaping"`` in
        ``cases``: no shaping)
    :param adapt: adaptation case: the agent that learns the new task from the meta-trained network, given the
        method's own agent arguments (``test.method_agents.<name>``, :func:`method_agent_kwargs`), which win over those
        it derives from ``test.agent``
    :param reward: shaping-only case: a learned reward that replaces the task's for the stock agent (LIRPG-META);
        ``None``: the task's reward (shaped by ``potential`` where there is one)
    :param cases: the meta-testing cases it takes part in
    :param domains: the domains it applies to (``None``: all)
    :param meta_train_as: reuse another method's meta-training (VANILLA MAML meta-tests OURS' theta)
    :param config_section: the section of the domain's config with this method's own settings (a part of its jobs'
        keys), e.g. ``"policy_maml"``; ``None``: none
    """

    name: str
    meta_train: MetaTrainFn | None
    potential: PotentialFn | None
    adapt: Adaptation | None
    cases: tuple[str, ...]
    domains: frozenset[str] | None = None
    meta_train_as: str | None = None
    config_section: str | None = None
    reward: RewardFn | None = None
    description: str = field(default="", compare=False)

    @property
    def artifact_key(self) -> str | None:
        """Whose meta-training this method's meta-testing reads (``None``: none)."""
        if self.meta_train_as is not None:
            return self.meta_train_as
        return self.name if self.meta_train is not None else None

    def applies_to(self, domain: str, case: str) -> bool:
        return case in self.cases and (self.domains is None or domain in self.domains)


# --- meta-training -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MultiTaskMetaTraining:
    """Meta-training by a :class:`~sb3_metashape.meta_dqn.multitask_dqn.MultiTaskDQN` subclass with the config's
    ``meta`` section (``total_timesteps`` env steps); the model and its prior are saved in the job's folder.

    :param cls: the algorithm (``MetaDQN``, ``NaiveAveragingDQN``, ``PEARLDQN``, ``MQLDQN``)
    :param policy_kwargs: policy arguments of this method (MDDQN: ``dueling=False``)
    :param section: a config section with this method's own arguments (PEARL: ``"pearl"``, MQL: ``"mql"``), merged over ``meta``'s
    """

    cls: type[MultiTaskDQN]
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    section: str | None = None

    def model(self, ctx: Context, train: TaskSet) -> MultiTaskDQN:
        """The untrained model of ``ctx``'s seed on the meta-training tasks ``train``."""
        config = dict(ctx.config["meta"])
        config.pop("total_timesteps")
        if self.cls is not MetaDQN:
            for key in ("inner_learning_rate", "first_order", "meta_gradient"):
                config.pop(key, None)
        if self.section is not None:
            config.update(ctx.config.get(self.section, {}))
        kwargs = {**config, "policy_kwargs": {**config.get("policy_kwargs", {}), **self.policy_kwargs}}
        return self.cls(ctx.domain.policy, train, seed=ctx.seed, device="cpu", **kwargs)

    def __call__(self, ctx: Context, train: TaskSet, folder: Path) -> MetaTrained:
        model = self.model(ctx, train).learn(ctx.config["meta"]["total_timesteps"])
        model.save(folder / MODEL_FILE)
        model.save_prior(folder / PRIOR_FILE)
        return MetaTrained(folder, model.num_timesteps, model._n_updates)


def _rainbow_meta_train(ctx: Context, train: TaskSet, folder: Path) -> MetaTrained:
    """RAINBOW + NAIVE AVERAGING: one Rainbow on all tasks, with MetaDQN's collection schedule and update count."""
    meta = ctx.config["meta"]
    k, steps = meta["meta_batch_size"], meta["steps_per_task"]
    env = MetaBatchVecEnv(train, k, steps, seed=ctx.seed)
    model = Rainbow(
        ctx.domain.policy, env, seed=ctx.seed, device="cpu", gamma=train.gamma, learning_starts=0,
        train_freq=(steps, "step"), gradient_steps=meta["gradient_steps"],
        batch_size=2 * k * meta["batch_size"],  # what one meta-update of MetaDQN reads
        buffer_size=meta["buffer_size"] * max(1, len(train) // k), n_steps=meta.get("n_steps", 3),
        policy_kwargs=dict(train.policy_kwargs), **ctx.config.get("rainbow", {}),
    ).learn(meta["total_timesteps"])
    model.save(folder / MODEL_FILE)
    return MetaTrained(folder, model.num_timesteps, model._n_updates)


@dataclass(frozen=True)
class PolicyGradientMetaTraining:
    """Meta-training of POLICY-BASED MAML, NORML or LIRPG-META with the shared collection schedule and update count
    of the config's ``meta`` section (one TRPO step per update) and their own settings from its ``policy_maml``
    section.

    On mazes one such meta-training takes hours, so it resumes: every ``checkpoint_iterations`` iterations it writes
    the model and the random states to :data:`CHECKPOINT_FILE` in the job's folder, and a job that finds one goes on
    from it. The resumed run ends with the model an uninterrupted one would have (the value head's step size is
    constant, so splitting ``learn`` changes no schedule). The runner removes a checkpoint of other inputs
    (:func:`~sb3_metashape.experiments.runner.execute_job`).

    :param cls: ``PolicyMAML``, ``NoRML`` or ``LIRPGMeta``
    :param checkpoint_iterations: meta-iterations between checkpoints
    """

    cls: type[PolicyMAML]
    checkpoint_iterations: int = 20

    def model(self, ctx: Context, train: TaskSet) -> PolicyMAML:
        """The untrained model of ``ctx``'s seed on the meta-training tasks ``train``."""
        meta = ctx.config["meta"]
        shared = {key: meta[key] for key in ("meta_batch_size", "steps_per_task", "gradient_steps")}
        return self.cls(ctx.domain.policy, train, seed=ctx.seed, device="cpu", **shared,
                        **ctx.config.get("policy_maml", {}))

    def __post_init__(self) -> None:
        if self.checkpoint_iterations < 1:
            raise ValueError(f"checkpoint_iterations must be >= 1, got {self.checkpoint_iterations}")

    def __call__(self, ctx: Context, train: TaskSet, folder: Path) -> MetaTrained:
        total = ctx.config["meta"]["total_timesteps"]
        checkpoint = folder / CHECKPOINT_FILE
        model = self.resume(checkpoint, train) if checkpoint.exists() else self.model(ctx, train)
        if callable(model.learning_rate):
            raise ValueError("a learning-rate schedule would change when learn is split at the checkpoints")
        chunk = self.checkpoint_iterations * model.meta_batch_size * model.steps_per_task
        while model.num_timesteps < total:
            before = model.num_timesteps
            model.learn(min(chunk, total - before), reset_num_timesteps=before == 0)
            if model.num_timesteps == before:
                raise RuntimeError(f"{self.cls.__name__}.learn stopped without an iteration at {before} env steps")
            if model.num_timesteps < total:
                self.save_checkpoint(model, checkpoint)
        model.save(folder / MODEL_FILE)
        checkpoint.unlink(missing_ok=True)
        return MetaTrained(folder, model.num_timesteps, model._n_updates)

    @staticmethod
    def save_checkpoint(model: PolicyMAML, path: Path) -> None:
        """Write ``model``, its task generator's state and the torch, numpy and ``random`` states to ``path`` at once
        (one atomic file)."""
        saved = io.BytesIO()
        model.save(saved)
        state = {"model": saved.getvalue(), "tasks": model._task_rng.bit_generator.state,
                 "torch": th.get_rng_state(), "numpy": np.random.get_state(), "random": random.getstate()}
        buffer = io.BytesIO()
        th.save(state, buffer)
        atomic_write_bytes(path, buffer.getvalue())

    def resume(self, path: Path, train: TaskSet) -> PolicyMAML:
        """The model of the checkpoint at ``path``, on ``train``, with the random states it was written with.

        :raises ValueError: ``path`` is not a readable checkpoint of ``cls``
        """
        try:
            state = th.load(path, weights_only=False)
            model = self.cls.load(io.BytesIO(state["model"]), task_sampler=train, device="cpu")
            model._task_rng.bit_generator.state = state["tasks"]  # not left to the pickled copy in SB3's data
            th.set_rng_state(state["torch"])  # after load: loading seeds the generators again
            np.random.set_state(state["numpy"])
            random.setstate(state["random"])
        except Exception as exc:
            raise ValueError(f"{path} is not a readable checkpoint of a {self.cls.__name__} meta-training ({exc!r}); "
                             "delete it to meta-train from the start") from exc
        return model


# --- shaping-only potentials ---------------------------------------------------------------------------------
def _prior_potential(ctx: Context, folder: Path | None, task: Task) -> tuple[Potential, float]:
    assert folder is not None
    prior = Prior.load(folder / PRIOR_FILE)
    return prior, prior.gamma


def _rainbow_potential(ctx: Context, folder: Path | None, task: Task) -> tuple[Potential, float]:
    assert folder is not None
    model = Rainbow.load(folder / MODEL_FILE, device="cpu")
    return model.potential, model.gamma


def _fixed(fn: Callable[[np.ndarray], np.ndarray]) -> PotentialFn:
    return lambda ctx, folder, task: (fn, ctx.distribution.gamma)


def _random_noise(ctx: Context, folder: Path | None, task: Task) -> tuple[Potential, float]:
    return RandomNoisePotential(ctx.config.get("random_noise_scale", 1.0), seed=ctx.seed), ctx.distribution.gamma


def _random_network(ctx: Context, folder: Path | None, task: Task) -> tuple[Potential, float]:
    dist = ctx.distribution
    potential = RandomNetworkPotential(dist.observation_space, seed=ctx.seed, gamma=dist.gamma,
                                       n_actions=int(dist.action_space.n),
                                       features_extractor_class=dist.policy_kwargs.get("features_extractor_class"),
                                       features_extractor_kwargs=dist.policy_kwargs.get("features_extractor_kwargs"))
    return potential, dist.gamma


def _layout_oracle(task: Task) -> Potential:
    from sb3_metashape.tasks.minigrid import LayoutOraclePotential  # only MiniGrid needs minigrid

    return LayoutOraclePotential(task)


#: ORACLE's potential of a task, per domain: ``Phi = V*``, read at the agent's cell
ORACLES: dict[str, Callable[[Task], Potential]] = {"mazes": OraclePotential, "minigrid": _layout_oracle}


def _oracle(ctx: Context, folder: Path | None, task: Task) -> tuple[Potential, float]:
    return ORACLES[ctx.domain.name](task), ctx.distribution.gamma


#: the scaled oracles ``Phi = c V*`` by registry name (``oracle_x0.25``: c = 0.25): what a potential's scale alone
#: costs an agent
SCALED_ORACLES = {f"oracle_x{scale:g}": scale for scale in (0.25, 0.5, 2.0)}


def _scaled_oracle(scale: float) -> PotentialFn:
    def potential(ctx: Context, folder: Path | None, task: Task) -> tuple[Potential, float]:
        oracle, gamma = _oracle(ctx, folder, task)
        return ScaledPotential(oracle, scale), gamma

    return potential


def _intrinsic_reward(ctx: Context, folder: Path | None, task: Task) -> IntrinsicReward:
    assert folder is not None
    return LIRPGMeta.load(folder / MODEL_FILE, device="cpu").intrinsic_reward()


# --- adaptation agents ----------------------------------------------------------------------------------------
def meta_test_agent_kwargs(ctx: Context) -> dict[str, Any]:
    """The meta-test agent settings shared by every method (``policy_kwargs`` excepted: see :func:`policy_kwargs`)."""
    agent = {k: v for k, v in ctx.config["test"]["agent"].items() if k != "policy_kwargs"}
    return {**agent, "seed": ctx.seed, "device": "cpu"}


#: where a method's own meta-test agent settings live, per case: over ``test.agent`` for the shaping case's stock
#: agent, and the adaptation agent's own arguments
OWN_AGENT_SECTIONS = {"shaping": "shaping_agents", "adaptation": "method_agents"}
#: what every method's meta-test agent shares, whatever its own settings (the paper fixes the data collection per
#: gradient step; we fix the batch, the replay buffer, the warm-up and the network too)
SHARED_AGENT_SETTINGS = ("train_freq", "gradient_steps", "batch_size", "buffer_size", "learning_starts",
                         "policy_kwargs", "gamma")


#: what every meta-trained method's meta-training shares, whatever its own settings (``method_meta``): the paper's
#: same env interactions and updates for every method
SHARED_META_SETTINGS = ("total_timesteps", "meta_batch_size", "steps_per_task", "gradient_steps")


def method_meta_settings(config: dict[str, Any], name: str) -> dict[str, Any]:
    """The ``meta`` section that method ``name`` meta-trains with: ``meta``, and over it the method's own
    ``method_meta.<name>`` (e.g. OURS' inner step size, chosen by ``sb3-metashape tune --method ours --grid
    meta.inner_learning_rate=...``). Without own settings it is ``meta`` itself.

    :param config: the resolved config
    :param name: the method that meta-trains (a method's ``artifact_key``)
    :return: the settings
    """
    own = (config.get("method_meta") or {}).get(name)
    return {**config["meta"], **own} if own else config["meta"]


def method_agent_kwargs(config: dict[str, Any], name: str, case: str = "adaptation") -> dict[str, Any]:
    """Method ``name``'s own settings of its meta-test agent in ``case`` (none by default): in the adaptation case
    its agent's arguments ``test.method_agents.<name>`` (e.g. the step size of POLICY-BASED MAML's policy-gradient
    steps), in the shaping case the stock agent's ``test.shaping_agents.<name>``, over ``test.agent``; chosen by
    ``sb3-metashape tune --method``."""
    return dict(config["test"].get(OWN_AGENT_SECTIONS[case], {}).get(name, {}))


def policy_kwargs(ctx: Context) -> dict[str, Any]:
    """Network of an agent built from scratch: the distribution's defaults updated by ``test.agent.policy_kwargs``."""
    return {**ctx.distribution.policy_kwargs, **ctx.config["test"]["agent"].get("policy_kwargs", {})}


def _from_theta(cls: type[MetaTestDQN]) -> Adaptation:
    def adapt(ctx: Context, folder: Path | None, env: gym.Env, own: dict[str, Any]) -> OffPolicyAlgorithm:
        assert folder is not None
        return cls.from_meta(folder / MODEL_FILE, env, **{**meta_test_agent_kwargs(ctx), **own})

    return Adaptation(cls, adapt)


def _from_random_init(**kwargs: Any) -> Adaptation:
    def adapt(ctx: Context, folder: Path | None, env: gym.Env, own: dict[str, Any]) -> OffPolicyAlgorithm:
        agent = {"gamma": ctx.distribution.gamma, "policy_kwargs": policy_kwargs(ctx), **meta_test_agent_kwargs(ctx)}
        return AdaptiveShapingDQN(ctx.domain.policy, env, **kwargs, **{**agent, **own})

    return Adaptation(AdaptiveShapingDQN, adapt)


def _rainbow_adapt(ctx: Context, folder: Path | None, env: gym.Env, own: dict[str, Any]) -> OffPolicyAlgorithm:
    """Rainbow keeps learning the new task from its naive-averaging weights, with the shared collection settings."""
    assert folder is not None
    agent = {k: v for k, v in meta_test_agent_kwargs(ctx).items()
             if k in ("learning_starts", "train_freq", "gradient_steps", "batch_size", "buffer_size", "seed")}
    agent.update(own)
    if isinstance(agent.get("train_freq"), int):
        agent["train_freq"] = (agent["train_freq"], "step")
    model = Rainbow.load(folder / MODEL_FILE, env=env, device="cpu", **agent)
    model._convert_train_freq()
    return model


def _policy_gradient_adapt(ctx: Context, folder: Path | None, env: gym.Env, own: dict[str, Any]) -> BaseAlgorithm:
    """Policy-gradient steps from POLICY-BASED MAML's or NORML's theta, one per ``train_freq / gradient_steps`` env
    steps of the shared agent settings, after the same ``learning_starts``; the step size is the method's own
    ``learning_rate`` (``own``) where it has one, else the meta-trained inner step size."""
    assert folder is not None
    agent = meta_test_agent_kwargs(ctx)
    train_freq, gradient_steps = agent["train_freq"], agent.get("gradient_steps", 1)
    if not isinstance(train_freq, int) or gradient_steps < 1 or train_freq % gradient_steps:
        raise ValueError(f"policy-gradient meta-testing needs a whole number of env steps per update; test.agent has "
                         f"train_freq {train_freq!r} and gradient_steps {gradient_steps!r}")
    settings = {"n_steps": train_freq // gradient_steps, "learning_starts": agent["learning_starts"],
                "seed": agent["seed"], "device": agent["device"]}
    return PolicyGradient.from_meta(folder / MODEL_FILE, env, **{**settings, **own})


_POLICY_GRADIENT = Adaptation(PolicyGradient, _policy_gradient_adapt)


# --- the registry -------------------------------------------------------------------------------------------------
MAZES = frozenset({"mazes"})
DISCRETE = frozenset({"cartpoles", "mazes", "coinrun", "minigrid"})

METHODS: dict[str, Method] = {m.name: m for m in [
    Method("ours", MultiTaskMetaTraining(MetaDQN), _prior_potential, _from_theta(AdaptiveShapingDQN), CASES,
           description="MetaDQN (Alg. 1); shaping by V_theta or adaptation by Alg. 2"),
    Method("no_shaping", None, None, None, ("shaping",), description="the stock agent on the raw task"),
    Method("naive_averaging", MultiTaskMetaTraining(NaiveAveragingDQN), _prior_potential,
           _from_theta(AdaptiveShapingDQN), CASES,
           description="one replay buffer for all tasks, plain Q-learning (Konidaris & Barto; Snel & Whiteson)"),
    Method("rainbow_naive_averaging", _rainbow_meta_train, _rainbow_potential, Adaptation(Rainbow, _rainbow_adapt),
           CASES, description="naive averaging with a Rainbow agent"),
    Method("mddqn", MultiTaskMetaTraining(MetaDQN, {"dueling": False}), _prior_potential,
           _from_theta(AdaptiveShapingDQN), CASES,
           description="MetaDQN without the dueling head: V = max_a Q, A = Q - V"),
    Method("vanilla_maml", None, None, _from_theta(VanillaMAMLDQN), ("adaptation",), meta_train_as="ours",
           description="Q-learning from OURS' theta without shaping"),
    Method("policy_maml", PolicyGradientMetaTraining(PolicyMAML), None, _POLICY_GRADIENT, ("adaptation",),
           DISCRETE, config_section="policy_maml",
           description="MAML-RL: REINFORCE inner step, TRPO outer step through it (Finn, Abbeel and Levine 2017)"),
    Method("norml", PolicyGradientMetaTraining(NoRML), None, _POLICY_GRADIENT, ("adaptation",), DISCRETE,
           config_section="policy_maml",
           description="POLICY-BASED MAML with a learned advantage A(s, a, s') in the inner step (Yang et al. 2019)"),
    Method("lirpg_meta", PolicyGradientMetaTraining(LIRPGMeta), None, None, ("shaping",), DISCRETE,
           config_section="policy_maml", reward=_intrinsic_reward,
           description="a meta-learned intrinsic reward that replaces the task's (Zheng et al. 2020)"),
    Method("pearl", MultiTaskMetaTraining(PEARLDQN, section="pearl"), None, _from_theta(PEARLMetaTestDQN),
           ("adaptation",), DISCRETE, config_section="pearl",
           description="PEARL with MD3QN: Q(s, a, z), z inferred from the task's transitions (Rakelly et al. 2019)"),
    Method("ours_pearl", None, None, _from_theta(PEARLAdaptiveShapingDQN), ("adaptation",), DISCRETE,
           meta_train_as="pearl", config_section="pearl",
           description="OURS + PEARL: PEARL's meta-training, Algorithm 2 on V(s, z) and A(s, z, .) at meta-test"),
    Method("mql", MultiTaskMetaTraining(MQLDQN, section="mql"), None, _from_theta(MQLMetaTestDQN),
           ("adaptation",), DISCRETE, config_section="mql",
           description="MQL with MD3QN: Q(s, a, z), z a GRU over recent history; reweighted meta-training data and "
                       "a proximal term at meta-test (Fakoor et al. 2020)"),
    Method("ours_mql", None, None, _from_theta(MQLAdaptiveShapingDQN), ("adaptation",), DISCRETE,
           meta_train_as="mql", config_section="mql",
           description="OURS + MQL: MQL's meta-training, Algorithm 2 on V(s, z) and A(s, z, .) at meta-test"),
    Method("manhattan", None, _fixed(manhattan_potential), None, ("shaping",), MAZES,
           description="negative Manhattan distance to the goal"),
    Method("euclidean", None, _fixed(euclidean_potential), None, ("shaping",), MAZES,
           description="negative Euclidean distance to the goal"),
    Method("random_noise", None, _random_noise, _from_random_init(potential_noise=1.0), CASES, MAZES,
           description="Gaussian noise wherever a potential is needed"),
    Method("random_network", None, _random_network, _from_random_init(), CASES, MAZES,
           description="V head of a randomly initialised MD3QN"),
    Method("oracle", None, _oracle, None, ("shaping",), frozenset(ORACLES),
           description="Phi = V* (the limit; not in the paper)"),
    *(Method(name, None, _scaled_oracle(scale), None, ("shaping",), MAZES,
             description=f"Phi = {scale:g} V*: V*'s ranks at another scale (a reference; not in the paper)")
      for name, scale in SCALED_ORACLES.items()),
]}


def get_method(name: str) -> Method:
    """The method called ``name``."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose from {sorted(METHODS)}")
    return METHODS[name]
