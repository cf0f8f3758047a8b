"""The jobs of a sweep and one job's execution. :mod:`~sb3_metashape.experiments.scheduler` runs them on a backend
(:mod:`~sb3_metashape.experiments.backends`: this process, a local process pool, or a Ray cluster).

A job is an independent unit: meta-train one method on one seed, measure a meta-trained prior's quality on a seed's
test tasks, or meta-test one method on one task of a seed. Each job writes its result file atomically when it
finishes (:mod:`~sb3_metashape.experiments.results`), and a job whose valid result file exists is not run again, so
an interrupted sweep loses at most the jobs in flight. Meta-train jobs are scheduled first; a job that reads a
meta-training starts as soon as it has finished.

Layout under the output folder::

    seed<k>/meta/<method>/        model.zip, prior.pt (artifacts), result.json (its record)   (a meta-train job)
    seed<k>/prior_quality/<method>.json                                   (a prior-quality job)
    seed<k>/test/<case>/<method>/task<i>.json                             (a meta-test job)

Meta-train and prior-quality jobs may live in a folder of their own (``plan(..., meta_out=...)``, ``--meta-out``):
the two cases of a domain then share one meta-training per method and seed, and its prior quality, since the keys of
these jobs do not depend on the case.

A job with a ``prefix`` lives under ``<prefix>/`` (the tuning's candidates: :mod:`~sb3_metashape.experiments.tuning`).

**Records without artifacts.** The result files are small records; the artifacts (models, priors) are large and
need not outlive a session (docs/experiments.md#a-sweep-longer-than-a-session). A meta-train record whose artifacts
are gone is run again only when a job that reads it has no record yet. A job that reads a meta-training records the
:func:`~sb3_metashape.experiments.results.weights_digest` of the artifacts it read (``meta_train_weights``), and its
record stands only while the meta-train record names the same weights
(:func:`~sb3_metashape.experiments.results.same_weights`: the same model; the prior file, computed from it, does not
count): when a meta-training that ran again differs from its record (the runs are deterministic on one machine, not
across CPUs), every recorded job that read the old artifacts runs again, so that no seed mixes two priors. The new
record lists the rebuild (``rebuilds``).
"""

from __future__ import annotations

import hashlib
import json
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stable_baselines3.common.utils import set_random_seed

from sb3_metashape.experiments.config import merge
from sb3_metashape.experiments.domains import Context, get_domain
from sb3_metashape.experiments.evaluation import checkpoints, meta_test
from sb3_metashape.experiments.methods import (METHODS, OWN_AGENT_SECTIONS, SHARED_AGENT_SETTINGS,
                                              SHARED_META_SETTINGS, MultiTaskMetaTraining, agent_arguments,
                                              get_method, method_agent_kwargs, method_meta_settings)
from sb3_metashape.experiments.prior_quality import REFERENCES, prior_quality, value_grid
from sb3_metashape.experiments.results import (CURVE_FIELDS, RESULT_FORMAT, artifacts_present, file_digest,
                                              read_result, same_weights, weights_digest, write_result)
from sb3_metashape.tasks import TaskSet
from sb3_metashape.common.files import atomic_write_text
from sb3_metashape.common.machine import machine
from sb3_metashape.common.threads import set_torch_threads
from sb3_metashape.version import __version__

__all__ = ["META_TRAIN", "META_TEST", "PRIOR_QUALITY", "Job", "Split", "check_method_agents", "check_method_meta",
           "plan", "execute_job", "checkpoints"]

META_TRAIN = "meta_train"
META_TEST = "meta_test"
#: a meta-learned prior's quality against the reference values on its seed's test tasks (needs its artifacts)
PRIOR_QUALITY = "prior_quality"
RESULT_FILE = "result.json"  # of a meta-train job, next to its artifacts


@dataclass(frozen=True)
class Split:
    """The meta-train / meta-test split of one seed (task indices), drawn once and shared by all methods."""

    seed: int
    train: tuple[int, ...]
    test: tuple[int, ...]


@dataclass(frozen=True, eq=False)
class Job:
    """One unit of a sweep.

    :param kind: :data:`META_TRAIN`, :data:`PRIOR_QUALITY` or :data:`META_TEST`
    :param domain: domain name
    :param method: the method (a meta-train job: the method whose meta-training it is)
    :param seed: the run's seed
    :param config: the resolved config of the sweep
    :param case: meta-test case (``"shaping"`` or ``"adaptation"``)
    :param task_index: meta-test task
    :param train_indices: meta-training tasks
    :param test_indices: a prior-quality job's tasks (its seed's meta-test tasks)
    :param dependency: the meta-train job whose artifacts a meta-test or prior-quality job reads
    :param home: the folder a meta-train or prior-quality job lives in when it is not the sweep's output folder
        (meta-training shared by the cases of a domain); ``None``: the output folder
    :param prefix: a folder above the job's usual path (e.g. a tuning candidate's), so that jobs that differ only
        in their config do not share an id; ``""`` (a sweep's jobs): none
    """

    kind: str
    domain: str
    method: str
    seed: int
    config: dict[str, Any]
    case: str | None = None
    task_index: int | None = None
    train_indices: tuple[int, ...] = ()
    test_indices: tuple[int, ...] = ()
    dependency: Job | None = None
    prefix: str = ""
    home: str | None = None

    @property
    def id(self) -> str:
        """The job's path under the output folder, e.g. ``seed0/meta/ours``, ``seed0/prior_quality/ours`` or
        ``seed0/test/shaping/ours/task7`` (under ``prefix/`` where the job has one)."""
        if self.kind == META_TRAIN:
            path = f"seed{self.seed}/meta/{self.method}"
        elif self.kind == PRIOR_QUALITY:
            path = f"seed{self.seed}/prior_quality/{self.method}"
        else:
            path = f"seed{self.seed}/test/{self.case}/{self.method}/task{self.task_index}"
        return f"{self.prefix}/{path}" if self.prefix else path

    @property
    def key(self) -> str:
        """A hash of everything the result depends on (a stale result of other inputs is refused on load)."""
        config = self.config
        inputs: dict[str, Any] = {"kind": self.kind, "domain": self.domain, "method": self.method, "seed": self.seed,
                                  "distribution": config.get("distribution")}
        section = get_method(self.method).config_section
        if section is not None:  # a method's own settings (not part of the other methods' keys)
            inputs[section] = config.get(section)
        if self.kind == META_TRAIN:
            inputs.update(meta=method_meta_settings(config, self.method), rainbow=config.get("rainbow"),
                          train=list(self.train_indices))
        elif self.kind == PRIOR_QUALITY:
            inputs.update(tasks=list(self.test_indices), meta_train=self.dependency.key if self.dependency else None)
        else:  # of the methods' own settings, only what this job's agent reads: its method's entry of its case
            test = {key: value for key, value in config["test"].items() if key not in OWN_AGENT_SECTIONS.values()}
            own = method_agent_kwargs(config, self.method, self.case)
            inputs.update(case=self.case, task=self.task_index, test={**test, "own": own} if own else test,
                          random_noise_scale=config.get("random_noise_scale"),
                          meta_train=self.dependency.key if self.dependency else None)
        return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:20]

    def folder(self, out: Path) -> Path:
        """The folder of a meta-train job's artifacts (under its ``home``, else the sweep's output folder)."""
        return (Path(self.home) if self.home is not None else out) / self.id

    def result_path(self, out: Path) -> Path:
        """The job's result file."""
        folder = self.folder(out)
        return folder / RESULT_FILE if self.kind == META_TRAIN else folder.with_name(f"{folder.name}.json")

    def load(self, out: Path) -> dict[str, Any]:
        """The job's validated result (:func:`~sb3_metashape.experiments.results.read_result`)."""
        n = len(checkpoints(self.config)) if self.kind == META_TEST else None
        return read_result(self.result_path(out), self.id, self.key, n)

    def has_artifacts(self, out: Path, record: dict[str, Any]) -> bool:
        """Whether the artifacts of this job's ``record`` are on disk (a job of another kind has none to lack)."""
        return self.kind != META_TRAIN or artifacts_present(self.result_path(out), record)

    def reads(self, record: dict[str, Any], dependency_record: dict[str, Any]) -> bool:
        """Whether this job's ``record`` was made from the meta-training that ``dependency_record`` describes (the
        same weights)."""
        return same_weights(record.get("meta_train_weights"), dependency_record.get("weights"))

    def context(self, verbose: int = 0) -> Context:
        """The :class:`~sb3_metashape.experiments.domains.Context` the method runs with (SB3's logs at verbose 2)."""
        config = self.config
        if self.kind == META_TRAIN:  # the method's own meta-training settings over meta
            config = {**config, "meta": method_meta_settings(config, self.method)}
        if verbose >= 2:
            loud = {"verbose": 1}
            config = merge(config, {"meta": loud, "test": {"agent": loud}})
        return get_domain(self.domain).context(config, self.seed)


def plan(domain: str, case: str, config: dict[str, Any], seeds: list[int], methods: list[str],
         meta_out: str | Path | None = None) -> tuple[list[Job], list[Split]]:
    """The jobs of a sweep, in the order they should start (meta-training, prior quality where the domain has
    reference values, meta-testing), and the split of each seed.

    :param domain: domain name
    :param case: ``"shaping"`` or ``"adaptation"``
    :param config: resolved config
    :param seeds: the runs' seeds (each draws its own split at the start)
    :param methods: the methods to meta-test (all must apply to the domain and case)
    :param meta_out: the folder of the meta-train jobs (``None``: the sweep's output folder); give the sweeps of
        both cases of a domain the same one, and they meta-train once
    :raises ValueError: a method named twice, a method that does not take part in ``case`` on ``domain``,
        ``test.method_agents`` naming one that has no adaptation agent on ``domain``, or bad ``method_meta``
        (:func:`check_method_meta`)
    """
    spec = get_domain(domain)
    if case not in spec.cases:
        raise ValueError(f"{domain} has no {case!r} case; its cases are {list(spec.cases)}")
    repeated = sorted({name for name in methods if methods.count(name) > 1})
    if repeated:
        raise ValueError(f"methods named more than once: {repeated}")
    for name in methods:
        if not get_method(name).applies_to(domain, case):
            raise ValueError(f"method {name!r} does not take part in {domain}/{case}")
    check_method_agents(domain, config)
    check_method_meta(config)
    distribution = spec.make_distribution(config.get("distribution"))
    split_config = config["split"]
    trainers: list[Job] = []
    qualities: list[Job] = []
    testers: list[Job] = []
    splits = []
    for seed in seeds:
        train, test = distribution.split(split_config["n_train"], split_config["n_test"], seed=seed)
        split = Split(seed, tuple(t.index for t in train), tuple(t.index for t in test))
        splits.append(split)
        meta_jobs: dict[str, Job] = {}
        for name in methods:
            artifact = get_method(name).artifact_key
            if artifact is not None and artifact not in meta_jobs:
                meta_jobs[artifact] = Job(META_TRAIN, spec.meta_training_name, artifact, seed, config,
                                          train_indices=split.train, home=None if meta_out is None else str(meta_out))
        trainers += meta_jobs.values()
        if domain in REFERENCES:  # every meta-learned potential against the reference values
            qualities += [Job(PRIOR_QUALITY, domain, artifact, seed, config, test_indices=split.test,
                              dependency=trainer, home=trainer.home)
                          for artifact, trainer in meta_jobs.items() if get_method(artifact).potential is not None]
        for name in methods:
            artifact = get_method(name).artifact_key
            testers += [Job(META_TEST, domain, name, seed, config, case=case, task_index=index,
                            dependency=meta_jobs.get(artifact) if artifact else None) for index in split.test]
    return trainers + qualities + testers, splits


def check_method_agents(domain: str, config: dict[str, Any]) -> None:
    """Refuse a method's own agent settings (``test.shaping_agents``, ``test.method_agents``) that would be silently
    unused or unfair, before any job runs: an entry for a method without an agent of that case on ``domain``, an
    argument its agent's constructor does not take, or one that every method shares
    (:data:`~sb3_metashape.experiments.methods.SHARED_AGENT_SETTINGS`).

    :param domain: domain name
    :param config: the resolved config
    :raises ValueError: such an entry, one that is not a mapping of arguments, or a bad argument
    """
    for case, section in OWN_AGENT_SECTIONS.items():
        entries = config["test"].get(section, {})
        if not isinstance(entries, dict):
            raise ValueError(f"test.{section} must map method names to mappings of agent arguments")
        for name, arguments in entries.items():
            if name not in METHODS or not METHODS[name].applies_to(domain, case) or not isinstance(arguments, dict):
                raise ValueError(f"test.{section}.{name}: needs a method of the {case} case on {domain} and a "
                                 f"mapping of its arguments, got {arguments!r}")
            adapt = METHODS[name].adapt
            agent = get_domain(domain).shaping_agent if adapt is None or case == "shaping" else adapt.agent
            _check_own_arguments(f"test.{section}.{name}", arguments, agent, SHARED_AGENT_SETTINGS,
                                 "the data per gradient step, the batch and the network of the protocol", "test.agent")


def check_method_meta(config: dict[str, Any]) -> None:
    """Refuse own meta-training settings (``method_meta``) that would be unused or unfair, before any job runs: an
    entry for a method that does not meta-train as a ``MultiTaskDQN``, an argument its algorithm does not take, or a
    count every method shares (:data:`~sb3_metashape.experiments.methods.SHARED_META_SETTINGS`).

    :param config: the resolved config
    :raises ValueError: such an entry, or one that is not a mapping of arguments
    """
    entries = config.get("method_meta") or {}
    if not isinstance(entries, dict):
        raise ValueError("method_meta must map method names to mappings of meta-training settings")
    trainers = {name: method.meta_train.cls for name, method in METHODS.items()
                if isinstance(method.meta_train, MultiTaskMetaTraining)}
    for name, settings in entries.items():
        if name not in trainers or not isinstance(settings, dict):
            raise ValueError(f"method_meta.{name}: needs a method that meta-trains as MultiTaskDQN (one of "
                             f"{sorted(trainers)}) and a mapping of its settings, got {settings!r}")
        _check_own_arguments(f"method_meta.{name}", settings, trainers[name], SHARED_META_SETTINGS,
                             "the env interactions and updates of the protocol", "meta")


def _check_own_arguments(where: str, arguments: dict[str, Any], cls: type, shared: tuple[str, ...], why: str,
                         home: str) -> None:
    """Refuse an argument of ``where`` that ``cls`` does not take, or one of ``shared`` (the same for every method:
    ``why``; it belongs in ``home``)."""
    unknown = sorted(set(arguments) - agent_arguments(cls))
    if unknown:
        raise ValueError(f"{where}: {cls.__name__} takes no {unknown}")
    common = sorted(set(arguments) & set(shared))
    if common:
        raise ValueError(f"{where}: {common} are the same for every method ({why}); set them in {home}")


# --- executing one job (in whichever process the backend chose) ---------------------------------------------
def _claim(folder: Path, key: str) -> None:
    """Make ``folder`` the folder of the job with ``key``: the hidden files there (a resumable meta-training's
    checkpoint) of a job with other inputs are removed first, so that a job resumes only its own; so are the
    temporary files of a write that was killed."""
    stamp = folder / ".key"
    own = stamp.is_file() and stamp.read_text() == key
    folder.mkdir(parents=True, exist_ok=True)
    for path in folder.glob(".*.tmp" if own else ".*"):
        if path.is_file():
            path.unlink(missing_ok=True)
    if not own:
        atomic_write_text(stamp, key)


def execute_job(job: Job, out: str | Path, torch_threads: int = 1, verbose: int = 0) -> dict[str, Any]:
    """Run ``job`` and write its result file atomically (artifacts first, the result last).

    :param job: the job
    :param out: the sweep's output folder
    :param torch_threads: torch threads of this job
    :param verbose: at 2, the agents print SB3's logs
    :return: the result record
    """
    set_torch_threads(torch_threads)  # workers share the machine's cores
    out = Path(out)
    start = time.perf_counter()
    set_random_seed(job.seed)
    ctx = job.context(verbose)
    method = get_method(job.method)
    extra: dict[str, Any] = {}
    env_steps = updates = 0
    if job.dependency is not None:  # the meta-training it reads, as its record names it
        source = json.loads(job.dependency.result_path(out).read_text())
        extra["meta_train_weights"] = source["weights"]
    if job.kind == META_TRAIN:
        assert method.meta_train is not None, f"{method.name} does not meta-train"
        folder = job.folder(out)
        previous = job.load(out) if job.result_path(out).exists() else None  # a record whose artifacts are gone
        _claim(folder, job.key)
        distribution = ctx.distribution
        train = TaskSet(distribution, [distribution.task(k) for k in job.train_indices],
                        name=f"{distribution.name}-train{job.seed}")
        trained = method.meta_train(ctx, train, folder)
        env_steps, updates = trained.env_steps, trained.updates
        artifacts = sorted(p for p in folder.iterdir()
                           if p.is_file() and p.name != RESULT_FILE and not p.name.startswith("."))
        extra.update(train_indices=list(job.train_indices), artifacts={p.name: file_digest(p) for p in artifacts},
                     weights={p.name: weights_digest(p) for p in artifacts})
        if previous is not None:
            extra["rebuilds"] = [*previous.get("rebuilds", []), {
                "host": previous["host"], "machine": previous.get("machine"), "finished_at": previous["finished_at"],
                "weights": previous["weights"], "weights_matched": same_weights(previous["weights"], extra["weights"])}]
    elif job.kind == PRIOR_QUALITY:
        assert method.potential is not None and job.dependency is not None
        tasks = [ctx.distribution.task(k) for k in job.test_indices]
        potential, _ = method.potential(ctx, job.dependency.folder(out), tasks[0])
        quality = prior_quality(potential, tasks, job.domain)
        extra.update(test_indices=list(job.test_indices), reference=quality["reference"], quality=quality["tasks"])
        if ctx.domain.has_optimal_values:  # Figure 2 draws the prior on the seed's first test maze
            extra["value_map"] = {"task_index": tasks[0].index, "values": value_grid(potential, tasks[0])}
    else:
        assert job.case is not None and job.task_index is not None
        folder = job.dependency.folder(out) if job.dependency is not None else None
        curve = meta_test(method, ctx, job.case, job.task_index, folder)
        env_steps, updates = curve["env_steps"], curve["updates"]
        extra.update(case=job.case, task_index=job.task_index,
                     curve={name: curve[name] for name in CURVE_FIELDS if name in curve})
    result = {
        "format": RESULT_FORMAT, "job": job.id, "kind": job.kind, "key": job.key, "domain": job.domain,
        "method": job.method, "seed": job.seed, "config": job.config, "package_version": __version__,
        "wall_time_s": round(time.perf_counter() - start, 3), "env_steps": int(env_steps), "updates": int(updates),
        "host": socket.gethostname(), "machine": machine(), "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **extra,
    }
    write_result(job.result_path(out), result)
    return result
