"""Where a catalog's jobs run: in this process (``LocalExecutor``), or on a Dask cluster (``DaskExecutor``).

Both run the same job functions (``catalog.strip_job``, ``catalog.file_job``) on the same plain-data jobs,
so outputs are byte-identical whichever runs them. On Dask:

- the client holds no point data: each job opens its own input and its neighbours' strips from the
  filesystem the workers share (the work folder: ``--tmp-dir`` on a shared filesystem for a real
  cluster) and commits its output atomically into the output folder;
- strip jobs run first, then every file job (each needs its neighbours' strips);
- a job whose worker dies is run again elsewhere (``retries``, default 2); a file's output is only
  committed when its job finished, so a retried job writes it once;
- a model is loaded once per worker process (``catalog._PREDICTORS``), not per task;
- the manifest is written by the client as results arrive (one writer).

``--scheduler local:N`` starts a ``LocalCluster`` of N single-threaded worker processes; an address
(``tcp://host:8786``) joins an existing cluster. Dask is optional: ``pip install 'fgcloud[dask]'``.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

from fgcloud.errors import OptionError


class LocalExecutor:
    """Jobs in this process, one after the other."""

    def strips(self, jobs: list[tuple]) -> dict[int, Path]:
        from fgcloud.runner.catalog import strip_job

        return {job[5]: Path(strip_job(*job)) for job in jobs}  # job[5]: the file's index

    def files(self, jobs: list, progress=None) -> Iterator[dict]:
        from fgcloud.runner.catalog import file_job

        for job in jobs:
            yield file_job(job, progress)

    def describe(self) -> dict:
        return {"executor": "local"}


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
        self._cluster = None
        self._scratch = None
        if scheduler.startswith("local"):
            _, _, n = scheduler.partition(":")
            try:
                workers = int(n) if n else 2
            except ValueError:
                raise OptionError(f"--scheduler {scheduler}: local:N with N worker processes") from None
            # the workers' scratch space in a locked work folder of our own, removed on close (Dask's default,
            # dask-scratch-space/ in the temp folder, stays behind)
            import dask

            from fgcloud.workdir import WorkFolder

            self._scratch = WorkFolder()
            scratch = str(self._scratch.__enter__())
            dask.config.set({"temporary-directory": scratch})
            self._cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                         dashboard_address=None, silence_logs=50, local_directory=scratch)
            self.client = Client(self._cluster)
        else:
            try:
                self.client = Client(scheduler, timeout=30)
            except OSError as exc:
                raise OptionError(f"--scheduler {scheduler}: cannot reach the scheduler ({exc})") from None
        self.ran: dict[str, list] = {}

    def strips(self, jobs: list[tuple]) -> dict[int, Path]:
        from fgcloud.runner.catalog import strip_job

        futures = {job[5]: self.client.submit(strip_job, *job, retries=self.retries, pure=False,  # job[5]: the index
                                              key=f"strip-{job[5]}-{time.time_ns()}") for job in jobs}
        return {i: Path(f.result()) for i, f in futures.items()}

    def files(self, jobs: list, progress=None) -> Iterator[dict]:
        from dask.distributed import as_completed

        from fgcloud.runner.catalog import file_job

        futures = [self.client.submit(file_job, job, retries=self.retries, pure=False,
                                      key=f"file-{job.index}-{time.time_ns()}") for job in jobs]
        t0, done, points = time.perf_counter(), 0, 0
        for future in as_completed(futures):
            result = future.result()
            done += 1
            if not result.get("empty"):  # (a file with no point inside the crop has no output)
                points += result["points_in"]
                self.ran.setdefault(f"{result['host']}:{result['pid']}", []).append(result["output"])
            if self.log:
                rate = points / max(time.perf_counter() - t0, 1e-9)
                self.log(f"fgcloud: {done}/{len(jobs)} files done, {rate:,.0f} points/s")
            yield result

    def describe(self) -> dict:
        return {"executor": "dask", "scheduler": self.scheduler, "retries": self.retries,
                "workers": {k: len(v) for k, v in self.ran.items()}}

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()
        if self._scratch is not None:
            self._scratch.__exit__()
            self._scratch = None
