"""Where a catalog's jobs run: in this process (``LocalExecutor``), or on a Dask cluster (``DaskExecutor``).

Both run the job functions they are given (the catalog's ``strip_job`` and ``file_job``) on the same
plain-data jobs, so outputs are byte-identical whichever runs them. On Dask:

- the client holds no point data: each job opens its own input and its neighbours' strips from the
  filesystem the workers share (the work folder: ``--tmp-dir`` on a shared filesystem for a real
  cluster) and commits its output atomically into the output folder;
- strip jobs run first, then every file job (each needs its neighbours' strips);
- a job whose worker dies is run again elsewhere (``retries``, default 2); a file's output is only
  committed when its job finished, so a retried job writes it once;
- a model is loaded once per worker process (``catalog._PREDICTORS``), not per task;
- the manifest is written by the client as results arrive (one writer).

``--scheduler local:N`` starts a scheduler in this process and N single-threaded workers (each a nanny
process and its worker process); an address (``tcp://host:8786``) joins an existing cluster. Dask is
optional: ``pip install 'fgcloud[dask]'``.

The local workers are not ``LocalCluster``'s multiprocessing children but ``python -m
distributed.cli.dask_spec`` subprocesses (``LocalWorkers``), each in a session of its own with its output
in a log file of the work folder. So a terminal's Ctrl-C or hangup reaches the client alone, which stops the
run and closes the workers (in the group they got the signal too and each printed a KeyboardInterrupt
traceback); the client starts no multiprocessing resource tracker, and a worker's own tracker, killed,
writes its complaints into the log, not onto the terminal. The scheduler's HTTP server (no dashboard is
started) takes a free port: on the default 8787 a second run printed Dask's "Port 8787 is already in use".
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from fgcloud.errors import FgcloudError, OptionError

#: seconds the local workers get to connect to the scheduler, then to go after the scheduler has closed
START_S = 120.0
STOP_S = 10.0


class LocalExecutor:
    """Jobs in this process, one after the other."""

    def strips(self, strip_job: Callable, jobs: list[tuple]) -> dict[int, Path]:
        return {job[5]: Path(strip_job(*job)) for job in jobs}  # job[5]: the file's index

    def files(self, file_job: Callable, jobs: list, progress=None) -> Iterator[dict]:
        for job in jobs:
            yield file_job(job, progress)

    def describe(self) -> dict:
        return {"executor": "local"}

    def close(self) -> None:
        """Nothing runs elsewhere: every job ended with its call."""


class DaskExecutor:
    """Jobs as tasks on a ``dask.distributed`` cluster (see the module docstring)."""

    def __init__(self, scheduler: str = "local:2", retries: int = 2, log=None) -> None:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise OptionError("--executor dask needs Dask: pip install 'fgcloud[dask]' (dask[distributed])") from None
        if retries < 0:
            raise OptionError(f"--retries must be >= 0 (got {retries})")
        self.retries, self.log = retries, log
        self.scheduler = scheduler
        #: a cluster this process did not start: closing the client does not stop the tasks already running
        self.remote = not scheduler.startswith("local")
        self._cluster = None
        self._workers = None
        self._scratch = None
        self.client = None
        if scheduler.startswith("local"):
            _, _, n = scheduler.partition(":")
            try:
                workers = int(n) if n else 2
            except ValueError:
                raise OptionError(f"--scheduler {scheduler}: local:N with N worker processes") from None
            if workers < 1:
                raise OptionError(f"--scheduler {scheduler}: local:N needs N >= 1 worker processes")
            if workers > (most := max(8, 4 * (os.cpu_count() or 1))):  # local:999 started ~145 workers, then hung
                raise OptionError(f"--scheduler {scheduler}: at most {most} local worker processes on this machine "
                                  f"({os.cpu_count()} cores); for more, start a cluster and give its tcp:// address")
            try:
                self._start_local(workers, LocalCluster, Client)
            except BaseException:  # an error or a stop signal while starting: nothing of the cluster stays
                self.close()
                raise
        else:
            try:
                self.client = Client(scheduler, timeout=30)
            except OSError as exc:
                raise OptionError(f"--scheduler {scheduler}: cannot reach the scheduler ({exc})") from None
        self.ran: dict[str, list] = {}

    def strips(self, strip_job: Callable, jobs: list[tuple]) -> dict[int, Path]:
        futures = {job[5]: self.client.submit(strip_job, *job, retries=self.retries, pure=False,  # job[5]: the index
                                              key=f"strip-{job[5]}-{time.time_ns()}") for job in jobs}
        for _ in self._completed(list(futures.values())):
            pass
        return {i: Path(f.result()) for i, f in futures.items()}

    def files(self, file_job: Callable, jobs: list, progress=None) -> Iterator[dict]:
        futures = [self.client.submit(file_job, job, retries=self.retries, pure=False,
                                      key=f"file-{job.index}-{time.time_ns()}") for job in jobs]
        t0, done, points = time.perf_counter(), 0, 0
        for future in self._completed(futures):
            result = future.result()
            done += 1
            if not result.get("empty"):  # (a file with no point inside the crop has no output)
                points += result["points_in"]
                self.ran.setdefault(f"{result['host']}:{result['pid']}", []).append(result["output"])
            if self.log:
                rate = points / max(time.perf_counter() - t0, 1e-9)
                self.log(f"fgcloud: {done}/{len(jobs)} files done, {rate:,.0f} points/s")
            yield result

    def _completed(self, futures: list) -> Iterator:
        """``futures`` as they complete; with local workers, an error once none of them is left (the
        scheduler would wait for a worker forever)."""
        from dask.distributed import as_completed

        seq = as_completed(futures)
        while not seq.is_empty():
            batch = seq.next_batch(block=False)
            if not batch:
                if self._workers is not None:
                    self._workers.check()
                time.sleep(0.05)
            yield from batch

    def describe(self) -> dict:
        return {"executor": "dask", "scheduler": self.scheduler, "retries": self.retries,
                "workers": {k: len(v) for k, v in self.ran.items()}}

    def _start_local(self, workers: int, LocalCluster, Client) -> None:
        # the workers' scratch space in a locked work folder of our own, removed on close (Dask's default,
        # dask-scratch-space/ in the temp folder, stays behind)
        import dask

        from fgcloud.workdir import WorkFolder

        self._scratch = WorkFolder()
        scratch = self._scratch.__enter__()
        dask.config.set({"temporary-directory": str(scratch)})
        # a scheduler only (the workers are LocalWorkers); its HTTP server on a free port, no dashboard
        self._cluster = LocalCluster(n_workers=0, dashboard_address=None, silence_logs=50,
                                     scheduler_kwargs={"dashboard_address": ":0"}, local_directory=str(scratch))
        self.client = Client(self._cluster)
        self._workers = LocalWorkers(self._cluster.scheduler_address, workers, scratch)
        self._workers.wait(self.client)

    def close(self) -> None:
        """Close the client, the scheduler, then the local workers and the work folder; each step runs even
        when one before it fails or a stop signal interrupts it. Once it returns, the local workers have
        stopped (they commit nothing more); a second call does nothing more."""
        try:
            if self.client is not None:
                self.client.close()
        finally:
            try:
                if self._cluster is not None:
                    self._cluster.close()  # tells the workers' nannies to close
                    self._cluster = None
            finally:
                try:
                    if self._workers is not None:
                        self._workers.stop()
                        self._workers = None
                finally:
                    if self._scratch is not None:
                        self._scratch.__exit__()
                        self._scratch = None


class LocalWorkers:
    """``n`` Dask workers for ``--scheduler local:N``: each ``python -m distributed.cli.dask_spec`` with one
    single-threaded nanny, started in a session of its own (the terminal's signals reach only the client)
    with stdout and stderr in ``folder/workers.log`` (see the module docstring)."""

    def __init__(self, address: str, n: int, folder: Path) -> None:
        import logging

        from distributed.worker_memory import parse_memory_limit

        self.log = folder / "workers.log"
        # each worker's share of the memory, as LocalCluster gives it
        limit = parse_memory_limit("auto", 1, total_cores=n, logger=logging.getLogger(__name__))
        # a nanny whose scheduler is gone (the client was SIGKILLed) closes, and its worker with it
        spec = {"cls": "distributed.Nanny", "opts": {"nthreads": 1, "local_directory": str(folder),
                                                      "memory_limit": limit, "death_timeout": 30}}
        env = dict(os.environ, DASK_TEMPORARY_DIRECTORY=str(folder))
        self.procs: list[subprocess.Popen] = []
        with open(self.log, "ab") as sink:
            for _ in range(n):
                self.procs.append(subprocess.Popen(
                    [sys.executable, "-m", "distributed.cli.dask_spec", address, "--spec", json.dumps(spec)],
                    stdin=subprocess.DEVNULL, stdout=sink, stderr=sink, env=env, start_new_session=True))

    def wait(self, client) -> None:
        """Until every worker has joined the scheduler; a worker that exits first is an error giving the
        last line of its log."""
        deadline = time.monotonic() + START_S
        while True:
            try:
                client.wait_for_workers(len(self.procs), timeout=0.5)
                return
            except TimeoutError:
                pass
            dead = [p for p in self.procs if p.poll() is not None]
            if dead or time.monotonic() > deadline:
                self._fail(f"a worker process exited ({dead[0].returncode}) while starting" if dead else
                           f"the workers did not join the scheduler in {START_S:g} s")

    def check(self) -> None:
        """An error if every worker process has exited (a nanny restarts a worker that dies, not itself)."""
        codes = [p.poll() for p in self.procs]
        if all(c is not None for c in codes):
            # a nanny killed leaves its worker process running a moment: it must not write into the work
            # folders that are removed as this error unwinds
            self._kill()
            self._fail(f"every worker process exited ({', '.join(map(str, codes))})")

    def _fail(self, how: str):
        lines = self.log.read_text(errors="replace").splitlines() if self.log.exists() else []
        errors = [ln.strip() for ln in lines if "Error" in ln]  # the log is removed with the work folder
        raise FgcloudError(f"--scheduler local:{len(self.procs)}: {how}"
                           + (f"; the workers' last error: {errors[-1]}" if errors else ""))

    def stop(self) -> None:
        """Wait for the workers to go (the scheduler told their nannies to close), then kill what is left,
        the process group of each (its nanny's worker process and resource tracker too)."""
        deadline = time.monotonic() + STOP_S
        try:
            for p in self.procs:
                if p.poll() is None:
                    try:
                        p.wait(max(deadline - time.monotonic(), 0.01))
                    except subprocess.TimeoutExpired:
                        pass
        finally:
            self._kill()

    def _kill(self) -> None:
        """SIGKILL each worker's process group (its nanny, the nanny's worker process and resource tracker),
        and wait until the group is gone (2 s at most: an orphan's zombie may wait for its reaper)."""
        for p in self.procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)  # the session's processes: pgid = the nanny's pid
            except (ProcessLookupError, PermissionError):
                pass
            if p.poll() is None:
                p.wait()
        deadline = time.monotonic() + 2.0
        for p in self.procs:
            while time.monotonic() < deadline:
                try:
                    os.killpg(p.pid, 0)
                except (ProcessLookupError, PermissionError):
                    break
                time.sleep(0.02)
