"""The distributed engine: Dask distributed (docs/sweeps.md says why it, not Ray).

:class:`TrialCluster` either starts a local cluster (worker processes on this machine, one thread each,
started and stopped with the study) or connects to an existing scheduler (``--address``). Trials run
through :func:`labd.studies.trial.run_trial`; a worker that dies takes its trial with it: the scheduler
does not retry it (``allowed-failures = 0``), the trial is recorded as failed.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from types import TracebackType
from typing import Any

from labd.core.errors import ConfigError


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _quiet_dask_logs() -> None:
    """Dask's own log lines stop short of CRITICAL in this process (run in each worker at close).

    A study that is closing (done, or stopped by Ctrl-C) races its workers' heartbeats against the
    scheduler's shutdown; dask logs a lost heartbeat as an ERROR with a traceback. The study's own
    rows already say which trials failed and why, so nothing the user needs is in those lines.
    """
    root = logging.getLogger("distributed")
    root.setLevel(logging.CRITICAL)
    for handler in root.handlers:
        handler.setLevel(logging.CRITICAL)


class TrialCluster:
    """A Dask client on a local cluster of ``workers`` processes, or on the scheduler at ``address``."""

    def __init__(self, workers: int = 2, address: str | None = None) -> None:
        self.workers = workers
        self.address = address
        self._cluster: Any = None
        self._client: Any = None

    def __enter__(self) -> TrialCluster:
        import dask
        from distributed import Client, LocalCluster

        # a trial whose worker died is failed, never resubmitted (a fault must not loop forever)
        dask.config.set(
            {
                "distributed.scheduler.allowed-failures": 0,
                # the workers' statistical profiler samples every thread's stack every 10 ms: a cost
                # to a trial that is one busy Python loop, for a dashboard nobody is looking at
                "distributed.worker.profile.enabled": False,
            }
        )
        try:
            if self.address:
                self._client = Client(self.address, timeout=10)
            else:
                # Ctrl-C goes to the whole foreground process group. The workers (and the trials' log
                # writers) are started with SIGINT ignored — an ignored signal stays ignored across
                # exec — so only this process sees it and stops the study in order.
                with _sigint_ignored():
                    self._cluster = LocalCluster(
                        n_workers=self.workers,
                        threads_per_worker=1,  # a trial is one busy loop: one per core
                        processes=True,
                        host="127.0.0.1",
                        dashboard_address=None,
                        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},  # its HTTP routes: any port
                        silence_logs=logging.ERROR,
                        memory_limit=0,  # a trial needs ~100 MB; no spilling or pausing
                    )
                self._client = Client(self._cluster)
        except OSError as err:
            self.close()
            where = self.address or "a local cluster"
            raise ConfigError(f"--address {where}: cannot reach the scheduler: {err}") from None
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def n_workers(self) -> int:
        info = self._client.scheduler_info(n_workers=-1)
        return len(info.get("workers", {}))

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any], keys: Iterable[str]) -> list[Any]:
        """Submit every item; returns the futures (in order)."""
        return [
            self._client.submit(fn, item, key=key, pure=False) for item, key in zip(items, keys, strict=True)
        ]

    def as_completed(self, futures: list[Any]) -> Iterator[tuple[Any, Any, BaseException | None]]:
        """(future, result, None) or (future, None, error) as each finishes.

        The results are fetched on the client's event loop, so this thread only ever waits on a
        condition: a Ctrl-C lands there cleanly, never inside distributed's blocking ``sync`` (whose own
        clean-up then logs a traceback of its own)."""
        from distributed import as_completed

        for fut, result in as_completed(futures, with_results=True, raise_errors=False):
            if fut.status == "finished":
                yield fut, result, None
            elif fut.status == "cancelled":
                continue
            else:
                yield fut, None, result[1]  # (type, exception, traceback)

    def cancel(self, futures: list[Any]) -> None:
        if self._client is not None and futures:
            self._client.cancel(futures, force=True)

    def close(self) -> None:
        from distributed.utils import silence_logging_cmgr

        with silence_logging_cmgr(logging.CRITICAL):  # the scheduler and nannies live in this process
            if self._cluster is not None and self._client is not None:
                # only the workers this study started; a shared cluster's workers are not ours to quiet
                self._client.run(_quiet_dask_logs, on_error="ignore")
            if self._client is not None:
                try:
                    self._client.close(timeout=10)
                finally:
                    self._client = None
            if self._cluster is not None:
                try:
                    self._cluster.close(timeout=20)
                finally:
                    self._cluster = None
