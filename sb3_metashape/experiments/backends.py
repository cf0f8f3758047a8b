"""Where a sweep's jobs run: in this process, a pool of local processes, or a Ray cluster.

Each backend runs :func:`~sb3_metashape.experiments.runner.execute_job` and returns a future of its result; the
scheduler (:func:`~sb3_metashape.experiments.scheduler.run_jobs`) keeps at most :attr:`Backend.slots` in flight.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

from sb3_metashape.experiments.runner import Job, execute_job

__all__ = ["Backend", "InProcessBackend", "LocalPoolBackend", "RayBackend", "make_backend"]


class Backend:
    """Where jobs run: :meth:`submit` returns a future of the job's result; at most :attr:`slots` run at once.

    :param torch_threads: torch threads of each job
    :param verbose: verbosity passed to the jobs
    """

    slots: int = 1

    def __init__(self, torch_threads: int = 1, verbose: int = 0) -> None:
        self.torch_threads = torch_threads
        self.verbose = verbose

    def submit(self, job: Job, out: Path) -> Future:
        raise NotImplementedError

    def shutdown(self, cancel: bool = False) -> None:
        """Release the workers (``cancel``: stop the jobs in flight)."""

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown(cancel=exc[0] is not None)


class InProcessBackend(Backend):
    """One job at a time in this process (``--workers 1``: no start-up cost, easiest to debug)."""

    def submit(self, job: Job, out: Path) -> Future:
        future: Future = Future()
        try:
            future.set_result(execute_job(job, out, self.torch_threads, self.verbose))
        except Exception as exc:  # the scheduler reports it; KeyboardInterrupt and the like stop the sweep
            future.set_exception(exc)
        return future


class LocalPoolBackend(Backend):
    """A pool of ``workers`` processes (spawned; each job sets torch to ``torch_threads`` threads).

    :param workers: number of processes
    """

    def __init__(self, workers: int, torch_threads: int = 1, verbose: int = 0) -> None:
        super().__init__(torch_threads, verbose)
        self.slots = workers
        os.environ.setdefault("OMP_NUM_THREADS", str(torch_threads))  # inherited by the spawned workers
        self.pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))

    def submit(self, job: Job, out: Path) -> Future:
        return self.pool.submit(execute_job, job, out, self.torch_threads, self.verbose)

    def shutdown(self, cancel: bool = False) -> None:
        if cancel:
            for process in list((self.pool._processes or {}).values()):  # None once the pool is shut down or broken
                process.terminate()  # jobs in flight die without a result file: they run again next time
        self.pool.shutdown(wait=not cancel, cancel_futures=True)


class RayBackend(Backend):
    """Every job is a Ray task (one CPU each) on the cluster at ``address``.

    The output folder must be on a filesystem every node sees (artifacts and results are files), and the package
    must be installed on every node. A Ray session that is already initialised (e.g. ``ray.init(num_cpus=2)``) is
    used as it is.

    :param address: ``"auto"``, ``"HOST:PORT"``, or ``None`` (the current session, else a new local one)
    :param workers: jobs in flight at once (``None``: the cluster's CPUs)
    """

    def __init__(self, address: str | None = None, workers: int | None = None, torch_threads: int = 1,
                 verbose: int = 0) -> None:
        super().__init__(torch_threads, verbose)
        try:
            import ray
        except ImportError as exc:
            raise RuntimeError("the Ray backend needs ray: pip install 'sb3-metashape[ray]'") from exc
        self.ray = ray
        self.owns_session = not ray.is_initialized()
        if self.owns_session:
            ray.init(address=address, runtime_env={"env_vars": {"OMP_NUM_THREADS": str(torch_threads)}},
                     log_to_driver=verbose > 0)
        self.slots = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        self.remote = ray.remote(num_cpus=1, max_retries=0)(execute_job)
        self.in_flight: list[Any] = []

    def submit(self, job: Job, out: Path) -> Future:
        ref = self.remote.remote(job, str(out), self.torch_threads, self.verbose)
        self.in_flight = [r for r in self.in_flight if not self.ray.wait([r], timeout=0)[0]] + [ref]
        return ref.future()

    def shutdown(self, cancel: bool = False) -> None:
        if cancel:
            for ref in self.in_flight:
                self.ray.cancel(ref, force=True)
        if self.owns_session:
            self.ray.shutdown()


def make_backend(backend: str, workers: int | None, torch_threads: int = 1, verbose: int = 0,
                 ray_address: str | None = None) -> Backend:
    """The backend called ``backend`` (``"local"`` or ``"ray"``; a Ray address implies ``"ray"``).

    :param backend: ``"local"`` (one process for ``workers == 1``, else a process pool) or ``"ray"``
    :param workers: parallel jobs (``None``: the machine's CPUs, or the Ray cluster's)
    :param torch_threads: torch threads per job
    :param verbose: verbosity of the jobs
    :param ray_address: Ray cluster address (``auto`` or ``HOST:PORT``)
    """
    if backend == "ray" or ray_address is not None:
        return RayBackend(ray_address, workers, torch_threads, verbose)
    if backend != "local":
        raise ValueError(f"unknown backend {backend!r}; choose 'local' or 'ray'")
    workers = workers or len(os.sched_getaffinity(0))
    if workers == 1:
        return InProcessBackend(torch_threads, verbose)
    return LocalPoolBackend(workers, torch_threads, verbose)
