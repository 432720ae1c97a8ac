"""Execute the study's runs: in this process, on a Dask LocalCluster, or on an existing scheduler.

:func:`execute_all` maps a function over the configurations of distinct runs:

* ``workers = 0``: in this process, one after the other (no Dask);
* default: a :class:`distributed.LocalCluster` of ``workers`` processes (default: one per core),
  ``threads_per_worker = 1`` (the runs are Python-bound: one process per core is the
  parallelism), closed afterwards;
* ``scheduler = "tcp://HOST:8786"``: an existing cluster (``dask scheduler`` / ``dask worker``,
  see docs/study.md); its workers need this package installed.

Each run is one task, its result returned to this process as soon as it ends (``on_result``:
the caller caches it at once, so an interrupted study resumes where it stopped). A run that
raises is reported (``on_result`` gets the exception, a line goes to stderr) and the others
go on. A progress bar is drawn on stderr when it is a terminal (:mod:`rtctrl.progress`). Not RT.
"""
from __future__ import annotations

import logging
import os
import sys
from typing import Any, Callable, Mapping, TextIO

from rtctrl.progress import ProgressBar

#: on_result(key, result or exception)
ResultCallback = Callable[[str, Any], None]


def _report(label: str, exc: BaseException, stream: TextIO) -> None:
    stream.write(f"rtctrl study: run {label} failed: {type(exc).__name__}: {exc}\n")
    stream.flush()


def execute_all(fn: Callable[[Any], Any], tasks: Mapping[str, Any], on_result: ResultCallback, *,
                labels: Mapping[str, str] | None = None, workers: int | None = None,
                scheduler: str | None = None, progress: bool | None = None,
                stream: TextIO | None = None) -> dict[str, Any]:
    """Run ``fn(task)`` for every ``key -> task`` of ``tasks``; returns ``{"mode", "workers"}``.

    ``labels[key]`` names a run in messages; ``progress`` None = a bar only on a terminal.
    """
    stream = sys.stderr if stream is None else stream
    labels = labels or {}
    if not tasks:
        return {"mode": "none", "workers": 0}
    with ProgressBar(len(tasks), stream, desc="study", unit="run", show=progress) as bar:
        if workers == 0 and scheduler is None:
            for key, task in tasks.items():
                try:
                    result = fn(task)
                except Exception as exc:            # one failed run must not stop the study
                    _report(labels.get(key, key), exc, stream)
                    result = exc
                on_result(key, result)
                bar.update(1)
            return {"mode": "process", "workers": 1}
        return _on_dask(fn, tasks, on_result, labels, workers, scheduler, bar, stream)


def _connect(client_type: Any, scheduler: str | None) -> Any:
    """A client of the existing scheduler at ``scheduler``; ConfigError (``--scheduler``, one line) when
    the address is malformed or nothing answers there (Dask's connect timeout, 30 s by default)."""
    from rtctrl.errors import ConfigError

    try:
        return client_type(scheduler)
    except (OSError, ValueError, TypeError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise ConfigError("--scheduler", f"cannot connect to the Dask scheduler {scheduler!r}: {reason}") from None


def _on_dask(fn: Callable[[Any], Any], tasks: Mapping[str, Any], on_result: ResultCallback,
             labels: Mapping[str, str], workers: int | None, scheduler: str | None, bar: ProgressBar,
             stream: TextIO) -> dict[str, Any]:
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is None:
        n = workers if workers is not None else (os.cpu_count() or 1)
        # silence_logs: Dask's own shutdown chatter (heartbeats to a closed scheduler) is noise here;
        # failed runs are reported by this module
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.CRITICAL)
        mode = "localcluster"
    else:
        mode = "scheduler"
    client = None
    try:
        # in the try: no leaked workers
        client = Client(cluster) if cluster is not None else _connect(Client, scheduler)
        n_workers = len(client.scheduler_info()["workers"])
        futures = {client.submit(fn, task, key=f"rtctrl-study-{key}", pure=False): key
                   for key, task in tasks.items()}
        for fut in as_completed(futures):
            key = futures[fut]
            try:
                result = fut.result()                 # re-raises the run's exception here
            except Exception as exc:                # also a run lost with its worker (cancelled)
                _report(labels.get(key, key), exc, stream)
                result = exc
            on_result(key, result)
            fut.release()
            bar.update(1)
        return {"mode": mode, "workers": n_workers}
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
