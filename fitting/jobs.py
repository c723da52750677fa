"""Independent jobs (fits of a sweep, calibration replicates) through dask.distributed.

:func:`run_jobs` submits ``fn(**kwargs)`` for every named job to a dask cluster: a
``LocalCluster`` of ``workers`` processes (one thread each) on this machine by default, or
the scheduler at ``scheduler`` (``tcp://host:8786``) to run the same jobs on a cluster.
Each job writes its own ``<folder>/<name>.json`` (atomically) from inside the worker, so a
lost worker costs the job it was running, not the sweep; a job whose file exists is not run
again (rerunning a sweep finishes what is missing). A job that raises, or whose worker dies
more often than dask's allowed failures, leaves ``<name>.error.txt`` instead and the others
go on. ``fn`` must be importable by the workers (a module-level function).
"""

from __future__ import annotations

import traceback
from pathlib import Path
from typing import Callable

from clothjax.atomic import read_json, write_json, write_text


def _run_one(fn: Callable, name: str, kwargs: dict, folder: str) -> str:
    """Run one job in a worker and write its result file; returns ``name``."""
    folder = Path(folder)
    result = fn(**kwargs)
    write_json(folder / f"{name}.json", result)      # strict JSON: NaN/inf as null with a <key>_reason
    err = folder / f"{name}.error.txt"
    if err.exists():
        err.unlink()
    return name


def load_results(folder: Path, names) -> dict[str, dict]:
    """The results that exist among ``names`` in ``folder``, with the non-finite numbers that the
    strict file wrote as null put back; a damaged file raises ``FileFormatError`` naming it."""
    out = {}
    for n in names:
        p = Path(folder) / f"{n}.json"
        if p.is_file():
            out[n] = read_json(p, what="a job's result file", restore=True)
    return out


def run_jobs(fn: Callable, jobs: dict[str, dict], folder: Path, *, scheduler: str | None = None,
             workers: int = 2, processes: bool = True, progress: bool = True, allowed_failures: int = 1,
             groups: dict[str, str] | None = None) -> dict[str, dict]:
    """Run the missing ``jobs`` (name → keyword arguments of ``fn``); returns every result
    that exists afterwards (name → the JSON ``fn`` returned). ``processes=False`` runs the
    workers as threads of this process (they then share its compiled functions). ``groups``
    (name → group) sends the jobs of one group to one worker where it can (jobs that share a
    compilation then compile once), any other worker taking them if that one is lost."""
    import dask
    from distributed import Client, LocalCluster, as_completed

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    todo = {n: k for n, k in jobs.items() if not (folder / f"{n}.json").is_file()}
    if todo:
        with dask.config.set({"distributed.scheduler.allowed-failures": allowed_failures,
                              "distributed.worker.daemon": False}):
            if scheduler is not None:
                client, cluster = Client(scheduler), None
            else:
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=processes,
                                       dashboard_address=None)
                client = Client(cluster)
            try:
                where = {}
                if groups:
                    client.wait_for_workers(1)
                    addrs = sorted(client.scheduler_info()["workers"])
                    order = list(dict.fromkeys(groups.get(n, n) for n in todo))
                    where = {g: addrs[i % len(addrs)] for i, g in enumerate(order)}
                futures = {}
                for n, k in todo.items():
                    w = where.get((groups or {}).get(n, n))
                    fut = client.submit(_run_one, fn, n, k, str(folder), key=f"job-{folder.name}-{n}", pure=False,
                                        workers=[w] if w else None, allow_other_workers=bool(w))
                    futures[fut] = n
                done = 0
                for fut in as_completed(futures):
                    name = futures[fut]
                    done += 1
                    try:
                        fut.result()
                        status = "done"
                    except Exception as exc:  # noqa: BLE001 - any job failure is recorded, the rest go on
                        write_text(folder / f"{name}.error.txt",
                                      "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
                        status = f"FAILED ({type(exc).__name__}: {exc})"
                    if progress:
                        print(f"[{done}/{len(todo)}] {name}: {status}", flush=True)
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
    return load_results(folder, jobs)
