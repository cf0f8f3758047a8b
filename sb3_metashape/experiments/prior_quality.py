"""Prior quality: how close a prior's values come to a reference value function, in rank, in scale and near the end.

Shaping by ``Phi = V_theta`` helps as much as ``V_theta`` resembles ``V*`` (the paper's Theorem 1), and it depends on
the values' scale, not only on their order. Each task's reference states and values (:class:`ReferenceValues`) give
the metrics of :func:`task_quality`:

- ``spearman``: the rank correlation of the prior's values with the reference values over the reference states;
- ``pearson`` and ``mae``: their linear correlation and mean absolute error (the scale);
- ``near_termination_prior``, ``near_termination_reference`` and ``near_termination_mae``: the mean prior value, the
  mean reference value and their mean absolute error at the states one step before termination.

:func:`prior_quality` gives them per task and their median and interquartile range over tasks. The references:

- **mazes** (:func:`maze_reference_values`): the true ``V*`` in closed form, over the free cells that can reach the
  goal (the goal, terminal, left out); one step before termination are the cells next to the goal (``V* = 1``: the
  step into the goal gives +1 and ends the episode).
- **cartpoles** (:func:`cartpole_reference_values`): ``V*`` is not known in closed form. States are collected by a
  random policy and by the :data:`CONTROLLER_GAINS` controller with epsilon-random actions (so that both
  near-failure and balanced states appear); from each, the controller is rolled out for up to ``horizon`` steps
  without a time limit (the shaping wrapper treats time-limit truncation as non-terminal, so a potential's target is
  the infinite-horizon value) and the discounted return is the reference. It is a lower bound on ``V*``: the value
  of one policy, which fails from some states an optimal policy might save. One step before termination are the
  last states of the rollouts that fail (reference 1: one reward, then the end). The controller balances every pole
  length of CartPoles' range [0.25, 5] from CartPole's reset states (verified on 20 lengths, 50 reset states each,
  1000 steps; :func:`controller_rollouts`).

``sb3-metashape prior-quality PRIOR [PRIOR ...] --domain mazes`` evaluates prior files on a seed's test tasks
(:func:`prior_file_quality`); a sweep measures each meta-learned prior in a job of its own
(:data:`~sb3_metashape.experiments.runner.PRIOR_QUALITY`), and its ``summary.json`` pools them
(:func:`sweep_prior_quality`). See docs/prior_quality.md.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import pearsonr, spearmanr

from sb3_metashape.experiments.config import load_config
from sb3_metashape.experiments.domains import get_domain
from sb3_metashape.experiments.stats import quartiles
from sb3_metashape.shaping.prior import Prior
from sb3_metashape.tasks import GridMazes, Task
from sb3_metashape.tasks.cartpoles import CartPoles, CartPolesVecEnv
from sb3_metashape.tasks.mazes import goal_distances

__all__ = ["CONTROLLER_GAINS", "METRICS", "REFERENCES", "DomainReference", "ReferenceValues",
           "cartpole_reference_values", "controller_actions", "controller_rollouts", "format_table",
           "maze_reference_values", "meta_test_tasks", "prior_file_quality", "prior_quality", "reference_values",
           "summarize_quality", "sweep_prior_quality", "task_quality", "value_grid"]

#: the metrics of a task, with the column header tables give them
METRICS = {"spearman": "Spearman", "pearson": "Pearson", "mae": "MAE", "near_termination_prior": "V near end",
           "near_termination_reference": "ref near end", "near_termination_mae": "MAE near end"}

#: the reference controller's gains on ``(x, x_dot, theta, theta_dot)``: push right iff ``gains . state > 0``
CONTROLLER_GAINS = np.array([1.0, 1.0, 20.0, 4.0])


@dataclass(frozen=True)
class ReferenceValues:
    """A task's reference states, as the env emits them, with their reference values.

    :param task_index: the task's index in its distribution
    :param observations: the reference states, shape ``(n, *obs_shape)``
    :param values: their reference values, shape ``(n,)``
    :param near_termination: states one step before termination, shape ``(m, *obs_shape)`` (``m`` may be 0)
    :param near_termination_values: their reference values, shape ``(m,)``
    """

    task_index: int
    observations: np.ndarray
    values: np.ndarray
    near_termination: np.ndarray
    near_termination_values: np.ndarray


# --- mazes: V* in closed form --------------------------------------------------------------------------------------
def maze_reference_values(task: Task) -> ReferenceValues:
    """``V*`` (:meth:`GridMazes.optimal_values`) over the free cells of a maze that can reach the goal, the goal left
    out; near termination: the cells next to the goal (``V* = 1``).

    :param task: a GridMazes task
    """
    cells, observations = GridMazes.free_cell_observations(task)
    distances = goal_distances(task.params["walls"], task.params["goal"])[cells[:, 0], cells[:, 1]]
    values = GridMazes.optimal_values(task)[cells[:, 0], cells[:, 1]]
    reachable, next_to_goal = distances > 0, distances == 1
    return ReferenceValues(task.index, observations[reachable], values[reachable], observations[next_to_goal],
                           values[next_to_goal])


# --- cartpoles: Monte-Carlo returns of a reference controller ---------------------------------------------------
def controller_actions(states: np.ndarray) -> np.ndarray:
    """The reference controller's actions: 1 (push right) where ``CONTROLLER_GAINS . state > 0``, else 0.

    :param states: ``(n, 4)`` cart-pole states ``(x, x_dot, theta, theta_dot)``
    """
    return (np.asarray(states) @ CONTROLLER_GAINS > 0).astype(np.int64)


def controller_rollouts(states: np.ndarray, pole_length: float, gamma: float,
                        horizon: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """Roll the reference controller out from each state for up to ``horizon`` steps, with no time limit.

    Each state is restored in a :class:`~sb3_metashape.tasks.CartPolesVecEnv` of the pole length (the arrays of the
    CartPole-v1 dynamics, the same trajectories as gymnasium's env with ``env.unwrapped.state = state``). With
    ``gamma = 0.99`` and ``horizon = 1000``, the return left out after the horizon is below ``0.99**1000 / 0.01 =
    0.004``.

    :param states: ``(n, 4)`` float64 states to start from
    :param pole_length: FULL pole length of the task
    :param gamma: discount factor
    :param horizon: the most steps of a rollout
    :return: the discounted return ``sum_t gamma**t r_t`` from each state, and the distinct states from which a
        rollout's next step terminated (one step before termination), shape ``(m, 4)``
    """
    states = np.asarray(states, dtype=np.float64)
    env = CartPolesVecEnv([pole_length] * len(states), max_episode_steps=horizon + 1, monitor=False)
    env.reset()
    env.state = states.copy()
    returns, discount = np.zeros(len(states)), 1.0
    alive = np.ones(len(states), dtype=bool)
    last_states = []
    for _ in range(horizon):
        before = env.state.copy()
        _, rewards, terminated, _ = env.step(controller_actions(before))
        returns += discount * rewards * alive
        discount *= gamma
        last_states.append(before[alive & terminated])
        alive &= ~terminated
        if not alive.any():
            break
    return returns, np.unique(np.concatenate(last_states), axis=0)


def _visited_states(pole_length: float, n_envs: int, max_episode_steps: int, epsilon: float,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The states visited in ``max_episode_steps`` steps of ``n_envs`` cart-poles (each reset when its episode ends,
    at the latest after ``max_episode_steps``), the first half driven by a random policy, the other half by the
    controller with probability ``epsilon`` of a random action.

    :return: the random policy's states and the controller's, ``(n_envs // 2 * max_episode_steps, 4)`` and the rest
    """
    env = CartPolesVecEnv([pole_length] * n_envs, max_episode_steps=max_episode_steps, monitor=False)
    env.seed(int(rng.integers(2**31)))
    env.reset()
    by_random = np.arange(n_envs) < n_envs // 2
    visited = []
    for _ in range(max_episode_steps):
        visited.append(env.state.copy())
        explore = by_random | (rng.random(n_envs) < epsilon)
        env.step(np.where(explore, rng.integers(2, size=n_envs), controller_actions(env.state)))
    states = np.stack(visited, axis=1)  # (env, step, 4)
    return states[by_random].reshape(-1, 4), states[~by_random].reshape(-1, 4)


def cartpole_reference_values(task: Task, n_states: int = 200, horizon: int = 1000, epsilon: float = 0.25,
                              n_envs: int = 10, seed: int = 0) -> ReferenceValues:
    """Monte-Carlo discounted returns of the reference controller (a lower bound on ``V*``) from states visited on
    the task; near termination: the last states of the rollouts that fail (reference 1).

    The states are ``n_states // 2`` drawn from what a random policy visits and as many from what the
    epsilon-perturbed controller visits, each on ``n_envs // 2`` cart-poles stepped for the task's
    ``max_episode_steps``. About 0.25 s per task on one core (200 states, horizon 1000).

    :param task: a CartPoles task (its pole length; the actions are the discrete ones)
    :param n_states: how many reference states
    :param horizon: the most steps of a rollout (:func:`controller_rollouts`)
    :param epsilon: the probability of a random action of the controller while collecting states
    :param n_envs: cart-poles stepped side by side while collecting states
    :param seed: seed of the collection (with the task's index)
    :raises ValueError: not a CartPoles task
    """
    if not isinstance(task.distribution, CartPoles):
        raise ValueError(f"{task.task_id} is not a CartPoles task: the cart-pole reference needs a pole length")
    rng = np.random.default_rng((seed, task.index))
    pole_length, gamma = task.params["pole_length"], task.distribution.gamma
    pools = _visited_states(pole_length, n_envs, task.distribution.max_episode_steps, epsilon, rng)
    states = np.concatenate([pool[rng.choice(len(pool), min(len(pool), n_states // 2), replace=False)]
                             for pool in pools])
    returns, near_termination = controller_rollouts(states, pole_length, gamma, horizon)
    return ReferenceValues(task.index, states.astype(np.float32), returns, near_termination.astype(np.float32),
                           np.ones(len(near_termination)))


@dataclass(frozen=True)
class DomainReference:
    """How a domain's reference values are obtained.

    :param description: what the reference is, for tables and records
    :param values: the reference values of a task
    """

    description: str
    values: Callable[[Task], ReferenceValues]


#: the domains with a reference, by the experiments' domain name
REFERENCES = {
    "mazes": DomainReference("V* in closed form", maze_reference_values),
    "cartpoles": DomainReference("Monte-Carlo return of the reference controller, a lower bound on V*",
                                 cartpole_reference_values),
}


def _reference(domain: str) -> DomainReference:
    if domain not in REFERENCES:
        raise ValueError(f"no reference values for the domain {domain!r}; prior quality knows {list(REFERENCES)}")
    return REFERENCES[domain]


def reference_values(tasks: Sequence[Task], domain: str) -> list[ReferenceValues]:
    """The reference values of each task of ``domain`` (one of :data:`REFERENCES`).

    :raises ValueError: a domain without a reference
    """
    return [_reference(domain).values(task) for task in tasks]


# --- the metrics ------------------------------------------------------------------------------------------------
def _correlation(measure: Callable[..., Any], predicted: np.ndarray, reference: np.ndarray) -> float | None:
    """``measure``'s correlation, ``None`` with fewer than three states or constant values on either side."""
    if len(reference) < 3 or np.ptp(predicted) == 0 or np.ptp(reference) == 0:
        return None
    return round(float(measure(predicted, reference).statistic), 6)


def _evaluate(prior: Any, observations: np.ndarray) -> np.ndarray:
    return np.asarray(prior(observations), dtype=np.float64).reshape(len(observations))


def task_quality(prior: Any, reference: ReferenceValues) -> dict[str, Any]:
    """The metrics of a prior on one task (:data:`METRICS`; ``None`` where not defined).

    :param prior: a potential ``prior(observations) -> values`` (a :class:`~sb3_metashape.Prior` or any callable)
    :param reference: the task's reference values
    :return: ``task_index``, ``n_states``, ``n_near_termination`` and the metrics
    """
    predicted = _evaluate(prior, reference.observations)
    row: dict[str, Any] = {
        "task_index": reference.task_index, "n_states": len(predicted),
        "n_near_termination": len(reference.near_termination),
        "spearman": _correlation(spearmanr, predicted, reference.values),
        "pearson": _correlation(pearsonr, predicted, reference.values),
        "mae": round(float(np.abs(predicted - reference.values).mean()), 6),
    }
    if len(reference.near_termination):
        near = _evaluate(prior, reference.near_termination)
        row.update(near_termination_prior=round(float(near.mean()), 6),
                   near_termination_reference=round(float(reference.near_termination_values.mean()), 6),
                   near_termination_mae=round(float(np.abs(near - reference.near_termination_values).mean()), 6))
    else:
        row.update(dict.fromkeys(("near_termination_prior", "near_termination_reference", "near_termination_mae")))
    return row


def summarize_quality(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per metric, its ``median``, ``q25``, ``q75``, ``mean`` and ``n`` over the tasks where it is defined (``None``
    where it is nowhere), and ``n_tasks``.

    :param rows: :func:`task_quality`'s rows
    """
    summary: dict[str, Any] = {"n_tasks": len(rows)}
    for metric in METRICS:
        values = np.array([row[metric] for row in rows if row[metric] is not None])
        summary[metric] = None if not len(values) else {
            **quartiles(values), "mean": round(float(values.mean()), 6), "n": len(values)}
    return summary


def _check_space(prior: Any, tasks: Sequence[Task], domain: str) -> None:
    if isinstance(prior, Prior) and tasks:
        prior.check_observation_space(tasks[0].distribution.observation_space, f"{domain} task")


def prior_quality(prior: Any, tasks: Sequence[Task], domain: str = "mazes",
                  references: list[ReferenceValues] | None = None) -> dict[str, Any]:
    """The metrics of a prior on each task and their median and IQR over the tasks.

    .. code-block:: python

        quality = prior_quality(Prior.load("prior.pt"), GridMazes().sample(10, seed=0), domain="mazes")
        quality["summary"]["spearman"]["median"]

    :param prior: a potential ``prior(observations) -> values`` (a :class:`~sb3_metashape.Prior` or any callable)
    :param tasks: tasks of ``domain``
    :param domain: one of :data:`REFERENCES` (``mazes`` or ``cartpoles``)
    :param references: the tasks' reference values, if already computed (:func:`reference_values`)
    :return: ``domain``, ``reference`` (what it is), ``tasks`` (one :func:`task_quality` row each) and ``summary``
        (:func:`summarize_quality`)
    :raises ValueError: a domain without a reference, or a :class:`~sb3_metashape.Prior` of another observation
        space than the tasks'
    """
    description = _reference(domain).description
    _check_space(prior, tasks, domain)
    references = reference_values(tasks, domain) if references is None else references
    rows = [task_quality(prior, reference) for reference in references]
    return {"domain": domain, "reference": description, "tasks": rows, "summary": summarize_quality(rows)}


def value_grid(prior: Any, task: Task) -> list[list[float | None]]:
    """The prior's value at every free cell of a maze with the agent there (``None`` at walls), row by row: what
    Figure 2 draws, as a sweep records it.

    :param prior: a potential ``prior(observations) -> values``
    :param task: a GridMazes task
    """
    cells, observations = GridMazes.free_cell_observations(task)
    grid = np.full(task.params["walls"].shape, np.nan)
    grid[cells[:, 0], cells[:, 1]] = _evaluate(prior, observations)
    return [[None if np.isnan(value) else round(float(value), 6) for value in row] for row in grid]


def sweep_prior_quality(records: list[dict[str, Any]], domain: str) -> dict[str, Any]:
    """The prior quality of each method of a sweep, from its prior-quality records (each seed's prior on its seed's
    test tasks, :func:`prior_quality`'s rows in ``quality``), pooled over seeds.

    :param records: the records, in the sweep's order
    :param domain: one of :data:`REFERENCES`
    :return: ``domain``, ``reference`` and ``methods``: per method, ``tasks`` (the rows, each with its ``seed``) and
        ``summary``
    """
    rows: dict[str, list[dict[str, Any]]] = {}
    for record in sorted(records, key=lambda r: r["seed"]):
        rows.setdefault(record["method"], []).extend({"seed": record["seed"], **row} for row in record["quality"])
    methods = {name: {"tasks": rows[name], "summary": summarize_quality(rows[name])}
               for name in dict.fromkeys(r["method"] for r in records)}
    return {"domain": domain, "reference": _reference(domain).description, "methods": methods}


# --- prior files (the command line) -------------------------------------------------------------------------------
def meta_test_tasks(domain: str, scale: str = "small", seed: int = 0, n_tasks: int = 40,
               config_file: str | Path | None = None) -> list[Task]:
    """The first ``n_tasks`` meta-test tasks of ``seed`` as a sweep at ``scale`` draws them.

    The split is the runner's, ``distribution.split(n_train, n_test, seed=seed)`` with the config's ``split``; where
    ``n_tasks`` is above ``n_test``, it is drawn with ``n_test = n_tasks``. Tasks are drawn one after the other, so
    its first ``n_test`` test tasks are the sweep's, and the rest are further unseen tasks.

    :param domain: the domain
    :param scale: a block of the domain's config file
    :param seed: the sweep's seed
    :param n_tasks: how many test tasks (>= 1)
    :param config_file: a config file instead of the packaged one
    """
    if n_tasks < 1:
        raise ValueError(f"need at least one task, got n_tasks={n_tasks}")
    config = load_config(domain, scale, config_file)
    distribution = get_domain(domain).make_distribution(config.get("distribution"))
    split = config["split"]
    _, test = distribution.split(split["n_train"], max(split["n_test"], n_tasks), seed=seed)
    return list(test)[:n_tasks]


def prior_file_quality(paths: Sequence[str | Path], domain: str, scale: str = "small", seed: int = 0,
                       n_tasks: int = 40, config_file: str | Path | None = None) -> dict[str, Any]:
    """The prior quality of each prior file on the seed's first ``n_tasks`` test tasks (:func:`meta_test_tasks`).

    :param paths: prior files (:meth:`Prior.save <sb3_metashape.Prior.save>`)
    :param domain: ``mazes`` or ``cartpoles``
    :param scale: a block of the domain's config file
    :param seed: the sweep's seed whose split gives the tasks
    :param n_tasks: how many test tasks
    :param config_file: a config file instead of the packaged one
    :return: ``domain``, ``scale``, ``seed``, ``task_indices``, ``reference`` and ``priors``: per file, its ``path``,
        ``tasks`` (the rows) and ``summary``
    :raises FileNotFoundError: a missing prior file
    :raises ValueError: a domain without a reference; a file that is not a valid prior, or a prior of another
        observation space (both name the file)
    """
    description = _reference(domain).description
    tasks = meta_test_tasks(domain, scale, seed, n_tasks, config_file)
    priors = [(str(path), Prior.load(path)) for path in paths]  # every file is checked before anything is computed
    for path, prior in priors:
        try:
            _check_space(prior, tasks, domain)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from exc
    references = reference_values(tasks, domain)
    records = []
    for path, prior in priors:
        quality = prior_quality(prior, tasks, domain, references)
        records.append({"path": path, "tasks": quality["tasks"], "summary": quality["summary"]})
    return {"domain": domain, "scale": scale, "seed": seed, "task_indices": [task.index for task in tasks],
            "reference": description, "priors": records}


def format_table(labels: Sequence[str], summaries: Sequence[dict[str, Any]]) -> str:
    """A plain-text table, one row per prior: the median over tasks of each metric (``-``: not defined).

    :param labels: what each row is (e.g. the prior's path)
    :param summaries: each prior's :func:`summarize_quality`
    """
    headers = ["prior", *METRICS.values()]
    rows = [[label, *("-" if summary[m] is None else f"{summary[m]['median']:.3f}" for m in METRICS)]
            for label, summary in zip(labels, summaries)]
    widths = [max(len(row[i]) for row in [headers, *rows]) for i in range(len(headers))]
    return "\n".join("  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in
                               enumerate(zip(row, widths))) for row in [headers, *rows])
