"""The scheduler of a sweep's jobs (:mod:`~sb3_metashape.experiments.runner`): which of them have valid records, and
running the others on a backend (:mod:`~sb3_metashape.experiments.backends`), each as soon as the meta-training it
reads has finished.

Meta-train jobs come first in a plan's order, so they are started first. A meta-train record whose artifacts are
gone is run again only when a job that reads it has no record yet; a meta-training that ran again and differs from
its record sends every recorded job that read the old artifacts back to run (the runner's "Records without
artifacts").
"""

from __future__ import annotations

import heapq
from concurrent.futures import FIRST_COMPLETED, Future, wait
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from sb3_metashape.experiments.runner import Job

if TYPE_CHECKING:
    from sb3_metashape.experiments.backends import Backend

__all__ = ["JobError", "load_records", "run_jobs"]


class JobError(RuntimeError):
    """A job of the sweep raised; the jobs finished before it keep their results."""


def load_records(jobs: list[Job], out: Path) -> dict[str, dict[str, Any]]:
    """The valid records of ``jobs``: each result file on disk, less those of jobs that read a meta-training whose
    record is missing or names other weights than they read (:meth:`Job.reads`).

    :raises ResultFileError: a result file that is corrupt or stale
    """
    records = {job.id: job.load(out) for job in jobs if job.result_path(out).exists()}
    return {job.id: records[job.id] for job in jobs if job.id in records and (
        job.dependency is None or job.dependency.id in records
        and job.reads(records[job.id], records[job.dependency.id]))}


def run_jobs(jobs: list[Job], out: Path, backend: Backend, progress: bool = True, verbose: int = 0,
             description: str = "jobs") -> dict[str, dict[str, Any]]:
    """Run the jobs that have no valid result yet, in order, each as soon as its dependency has finished.

    A meta-train job with a record but without its artifacts runs again only if a job that reads it has to run.
    When a meta-training finishes, the records of the jobs that read it are checked against its weights, and those
    made from other weights run again (see :mod:`~sb3_metashape.experiments.runner`).

    On a failing job no new job starts; the jobs in flight finish (and keep their results), then :class:`JobError`
    is raised. An interrupt (Ctrl-C) stops the jobs in flight.

    :param jobs: the jobs, in priority order (:func:`~sb3_metashape.experiments.runner.plan`)
    :param out: the output folder
    :param backend: where the jobs run
    :param progress: show a tqdm progress bar over the jobs
    :param verbose: at 1 and above, a line per finished job
    :param description: the progress bar's label
    :return: the record of every job, by job id (a meta-train record may lack its artifacts)
    :raises ResultFileError: an existing result file is corrupt or stale
    :raises JobError: a job raised
    """
    results = {job.id: job.load(out) for job in jobs if job.result_path(out).exists()}
    readers: dict[str, list[tuple[int, Job]]] = {}
    for priority, job in enumerate(jobs):
        if job.dependency is not None:
            readers.setdefault(job.dependency.id, []).append((priority, job))
    orphans = set(readers) - {job.id for job in jobs}
    if orphans:
        orphan = readers[min(orphans)][0][1]
        raise RuntimeError(f"jobs whose meta-training is not part of the sweep: {orphan.id}, ...")
    for job in jobs:  # a record made from other weights than its meta-training's record names
        if job.id in results and job.dependency is not None and job.dependency.id in results \
                and not job.reads(results[job.id], results[job.dependency.id]):
            del results[job.id]
    pending = {job.id for job in jobs if job.id not in results}
    for job in jobs:  # a recorded meta-training without its artifacts, which a pending job needs
        if job.id in results and not job.has_artifacts(out, results[job.id]) \
                and any(reader.id in pending for _, reader in readers.get(job.id, [])):
            pending.add(job.id)
            del results[job.id]
    # jobs that can start, as a heap in priority order, and jobs waiting for their meta-training, by its id
    ready: list[tuple[int, Job]] = []
    waiting: dict[str, list[tuple[int, Job]]] = {}
    for priority, job in enumerate(jobs):
        if job.id in pending:
            if job.dependency is None or job.dependency.id not in pending:
                ready.append((priority, job))
            else:
                waiting.setdefault(job.dependency.id, []).append((priority, job))
    running: dict[Future, Job] = {}
    failed: tuple[Job, BaseException] | None = None
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(pending), desc=description, unit="job",
               disable=not progress, dynamic_ncols=True)
    if verbose and len(pending) < len(jobs):
        bar.write(f"{len(jobs) - len(pending)} of {len(jobs)} jobs already recorded, skipping them")
    try:
        while ready or waiting or running:
            while ready and failed is None and len(running) < backend.slots:
                _, job = heapq.heappop(ready)
                if verbose >= 2:
                    bar.write(f"start {job.id}")
                running[backend.submit(job, out)] = job
            if not running:
                if failed is None:  # a dependency that is itself waiting: plan() makes none
                    raise RuntimeError(f"jobs that can never start: {next(iter(waiting.values()))[0][1].id}, ...")
                break  # what is left waits for the failed job
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                job = running.pop(future)
                error = future.exception()
                if error is not None:
                    failed = failed or (job, error)
                    bar.write(f"FAILED {job.id}: {type(error).__name__}: {error}")
                    continue
                results[job.id] = future.result()
                for waiter in waiting.pop(job.id, []):
                    heapq.heappush(ready, waiter)
                stale = [(priority, reader) for priority, reader in readers.get(job.id, [])
                         if reader.id in results and not reader.reads(results[reader.id], results[job.id])]
                for priority, reader in stale:  # recorded from the weights this meta-training replaced
                    del results[reader.id]
                    heapq.heappush(ready, (priority, reader))
                if stale:
                    bar.total += len(stale)
                    bar.write(f"{job.id} differs from its record: {len(stale)} jobs that read it run again")
                bar.update(1)
                if verbose:
                    bar.write(_describe(results[job.id]))
    except BaseException:
        backend.shutdown(cancel=True)
        raise
    finally:
        bar.close()
    if failed is not None:
        job, error = failed
        raise JobError(f"job {job.id} failed ({type(error).__name__}: {error}); the {len(results)} finished jobs "
                       "kept their results: run the same command again to go on") from error
    return results


def _describe(result: dict[str, Any]) -> str:
    text = (f"done {result['job']}: {result['wall_time_s']:.1f} s, {result['env_steps']} env steps, "
            f"{result['updates']} updates")
    if "curve" in result:
        text += f", final return {result['curve']['returns'][-1]:.2f}"
    return text
