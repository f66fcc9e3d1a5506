"""Engines of a campaign: where its independent seeded runs execute (issue 19).

A campaign is a list of tasks ``(key, args)`` of one worker function ``fn(*args) -> dict``
(a pure function of its arguments: the seeds are in ``args``, so a run's numbers do not
depend on the engine, on the number of workers or on the order in which they finish).

* :class:`LocalEngine`: a ``ProcessPoolExecutor`` on this machine (``--engine local``).
* :class:`DaskEngine`: a Dask ``distributed`` cluster (``--engine dask``): a ``LocalCluster``
  of worker processes on 127.0.0.1 (no address), or an existing cluster (``--scheduler
  tcp://host:8786``, started with ``dask scheduler`` / ``dask worker``; docs/campaigns.md).

Both yield :class:`Outcome` objects as runs finish; the caller writes the per-run files (on
the client side: a remote cluster needs no shared file system).  A worker lost mid-run (its
process killed, its machine gone) is not a failed campaign: the run is submitted again, up
to ``retries`` times (Dask's scheduler also reschedules the tasks of a lost worker by
itself, up to ``distributed.scheduler.allowed-failures``).  An exception raised *by* the
worker function is a failed run, not retried (it would fail again the same way).

Nothing of Dask is imported until a :class:`DaskEngine` is entered.
"""
from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

#: single-threaded BLAS / numba in every worker: the runs are the parallelism (and a run's
#: floating-point reductions do not depend on a thread count)
THREAD_ENV = {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                               "NUMBA_NUM_THREADS")}
ENGINES = ("local", "dask")


class EngineError(Exception):
    """An engine cannot start (bad scheduler address, no workers, Dask missing): one line."""


@dataclass
class Outcome:
    key: str
    result: dict | None      # the worker function's result, None when the run failed
    error: str | None = None  # why it failed ("ExceptionType: message")
    attempts: int = 1         # submissions it took (> 1: retried after a lost worker)


def _worker_init():
    os.environ.update(THREAD_ENV)


def _one_line(exc: BaseException) -> str:
    msg = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


class LocalEngine:
    """Worker processes on this machine (``concurrent.futures``)."""

    name = "local"

    def __init__(self, workers: int | None = None, retries: int = 3):
        if workers is not None and workers < 1:
            raise EngineError("--workers must be >= 1")
        self.workers = workers or os.cpu_count() or 1
        self.retries = retries

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def describe(self) -> dict:
        return {"engine": "local", "workers": self.workers}

    def run(self, fn: Callable, tasks: Iterable[tuple[str, tuple]]) -> Iterator[Outcome]:
        pending = dict(tasks)
        attempts = dict.fromkeys(pending, 0)
        while pending:
            broken = False
            ex = ProcessPoolExecutor(max_workers=self.workers, initializer=_worker_init)
            try:
                futs = {}
                for k, a in pending.items():
                    attempts[k] += 1
                    futs[ex.submit(fn, *a)] = k
                for fut in as_completed(futs):
                    k = futs[fut]
                    try:
                        res = fut.result()
                    except BrokenProcessPool as exc:
                        # a worker process died (killed, out of memory): every unfinished run
                        # of this pool is lost with it; they go to a fresh pool
                        broken = True
                        if attempts[k] > self.retries:
                            del pending[k]
                            yield Outcome(k, None, f"worker lost {attempts[k]} times: {_one_line(exc)}",
                                          attempts[k])
                        continue
                    except Exception as exc:  # noqa: BLE001 - the worker function raised: a failed run
                        del pending[k]
                        yield Outcome(k, None, _one_line(exc), attempts[k])
                        continue
                    del pending[k]
                    yield Outcome(k, res, None, attempts[k])
            except BaseException:
                # interrupted (Ctrl-C, the caller stopped iterating): do not run the rest
                ex.shutdown(wait=False, cancel_futures=True)
                raise
            ex.shutdown(wait=True)
            if not broken:
                break


class DaskEngine:
    """A Dask ``distributed`` cluster: a new ``LocalCluster`` (``scheduler=None``) or the one
    at ``scheduler`` ("tcp://host:port").  Use as a context manager: the cluster it started
    (worker processes, ports) is closed on exit, whatever happened."""

    name = "dask"

    def __init__(self, scheduler: str | None = None, workers: int | None = None, retries: int = 3,
                 connect_timeout: float = 10.0, worker_timeout: float = 60.0):
        if workers is not None and workers < 1:
            raise EngineError("--workers must be >= 1")
        if scheduler is not None and workers is not None:
            raise EngineError("--workers sizes a LocalCluster; the cluster at --scheduler has its own "
                              "workers (start more with `dask worker`)")
        self.scheduler = scheduler
        self.workers = workers or (None if scheduler else (os.cpu_count() or 1))
        self.retries = retries
        self.connect_timeout = connect_timeout
        self.worker_timeout = worker_timeout
        self.cluster = None
        self.client = None
        self._depth = 0     # nested ``with``: only the outermost one starts and closes

    def __enter__(self):
        if self._depth:
            self._depth += 1
            return self
        try:
            import logging

            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise EngineError(f"--engine dask needs the packages dask and distributed "
                              f"(requirements/lock.txt; ./flexobs setup): {_one_line(exc)}") from None
        try:
            if self.scheduler is None:
                self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                            host="127.0.0.1", scheduler_port=0, dashboard_address=None,
                                            silence_logs=logging.ERROR, env=dict(THREAD_ENV))
                self.client = Client(self.cluster, timeout=self.connect_timeout)
            else:
                addr = self.scheduler if "://" in self.scheduler else f"tcp://{self.scheduler}"
                # the client's own connection errors are logged *and* raised: keep them to the one
                # line of the raised error
                logging.getLogger("distributed").setLevel(logging.CRITICAL)
                self.client = Client(addr, timeout=self.connect_timeout)
                self.client.wait_for_workers(1, timeout=self.worker_timeout)
                self._check_workers()
        except EngineError:
            self.__exit__(None, None, None)
            raise
        except (OSError, ValueError, TypeError, TimeoutError) as exc:
            self.__exit__(None, None, None)
            where = f"the Dask scheduler at {self.scheduler!r}" if self.scheduler else "a Dask LocalCluster"
            if isinstance(exc, TimeoutError) and self.client is not None and self.client.status == "running":
                raise EngineError(f"{where} has no workers after {self.worker_timeout:.0f} s "
                                  f"(start some: dask worker {self.scheduler})") from None
            raise EngineError(f"cannot use {where}: {_one_line(exc)}") from None
        self._depth = 1
        return self

    def _check_workers(self):
        """Every worker of an existing cluster must import this flexobs_core (same checkout)."""
        from flexobs_core.studies import campaigns
        got = self.client.run(campaigns.worker_probe)
        want = campaigns.worker_probe()
        bad = {w: v for w, v in got.items() if v != want}
        if bad:
            w, v = next(iter(bad.items()))
            raise EngineError(f"{len(bad)} of {len(got)} workers of {self.scheduler} differ from this client "
                              f"(e.g. {w}: {v}; here: {want}): run `dask worker` from this project's "
                              f"environment (./flexobs exec dask worker ...)")

    def __exit__(self, *exc):
        self._depth = max(self._depth - 1, 0)
        if self._depth:
            return False
        for obj in (self.client, self.cluster):
            if obj is not None:
                try:
                    obj.close()
                except Exception:  # noqa: BLE001, S110 - closing after a failure: nothing left to report
                    pass
        self.client = self.cluster = None
        return False

    def describe(self) -> dict:
        n = len(self.client.scheduler_info(n_workers=-1)["workers"]) if self.client is not None else None
        return {"engine": "dask", "scheduler": self.scheduler or "LocalCluster", "workers": n}

    def worker_pids(self) -> dict:
        """{worker address: process id} (used by the lost-worker test)."""
        return self.client.run(os.getpid)

    def run(self, fn: Callable, tasks: Iterable[tuple[str, tuple]]) -> Iterator[Outcome]:
        from distributed import as_completed as dask_as_completed
        from distributed.client import FutureCancelledError
        from distributed.comm.core import CommClosedError
        from distributed.scheduler import KilledWorker
        # a worker (or the connection to it) gone: run again; anything else the function raised
        lost = (KilledWorker, CommClosedError, FutureCancelledError)
        args = dict(tasks)
        attempts = dict.fromkeys(args, 0)

        def submit(k):
            attempts[k] += 1
            # a key of our own: readable on the dashboard, new for every retry
            return self.client.submit(fn, *args[k], key=f"flexobs-{k}-a{attempts[k]}", pure=False)

        futs = {submit(k): k for k in args}
        ac = dask_as_completed(list(futs))
        for fut in ac:
            k = futs.pop(fut)
            if fut.status == "finished":
                try:
                    res = fut.result()
                except lost as exc:  # the result went with a worker before we fetched it
                    res, err = None, exc
                else:
                    err = None
            else:
                try:
                    res, err = None, fut.exception()
                except Exception as exc:  # noqa: BLE001 - cancelled (its worker or the scheduler went away)
                    res, err = None, exc
            fut.release()
            if err is None:
                yield Outcome(k, res, None, attempts[k])
            elif isinstance(err, lost) and attempts[k] <= self.retries:
                nf = submit(k)
                futs[nf] = k
                ac.add(nf)
            else:
                yield Outcome(k, None, _one_line(err), attempts[k])


def make_engine(engine: str = "local", workers: int | None = None, scheduler: str | None = None,
                connect_timeout: float = 10.0):
    """The engine of the CLI options ``--engine``, ``--workers``, ``--scheduler``,
    ``--connect-timeout``."""
    if engine not in ENGINES:
        raise EngineError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if not (connect_timeout > 0):
        raise EngineError(f"--connect-timeout must be > 0, got {connect_timeout}")
    if engine == "local":
        if scheduler is not None:
            raise EngineError("--scheduler needs --engine dask")
        return LocalEngine(workers)
    return DaskEngine(scheduler, workers, connect_timeout=connect_timeout)


class Progress:
    """Runs done / failed / retried, rate and ETA on stderr: one line redrawn in place on a
    terminal, plain lines (every 10 % or ``every_s``) otherwise (CI logs)."""

    def __init__(self, total: int, label: str = "runs", stream=None, enabled: bool = True,
                 tty: bool | None = None, every_s: float = 30.0, width: int = 24):
        self.total, self.label, self.enabled = total, label, enabled
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.every_s, self.width = every_s, width
        self.done = self.failed = self.retried = 0
        self.t0 = time.perf_counter()
        self._last_t, self._last_decile = -1e9, -1

    def line(self) -> str:
        el = time.perf_counter() - self.t0
        n = self.done + self.failed
        rate = n / el if el > 0 else 0.0
        eta = (self.total - n) / rate if rate > 0 else float("nan")
        eta_s = f"{eta:5.0f} s" if eta == eta else "    ? s"
        bar = ""
        if self.tty:
            fill = int(self.width * n / self.total) if self.total else self.width
            bar = "[" + "#" * fill + "." * (self.width - fill) + "] "
        return (f"  {bar}{n}/{self.total} {self.label}  failed {self.failed}  retried {self.retried}  "
                f"{rate:6.2f}/s  elapsed {el:5.0f} s  ETA {eta_s}")

    def update(self, outcome: Outcome | None = None) -> None:
        if outcome is not None:
            if outcome.result is None:
                self.failed += 1
            else:
                self.done += 1
            self.retried += outcome.attempts - 1
        if not self.enabled:
            return
        n = self.done + self.failed
        if self.tty:
            self.stream.write("\r" + self.line() + " ")
            self.stream.flush()
            return
        now = time.perf_counter()
        decile = 10 * n // self.total if self.total else 10
        if n == self.total or decile > self._last_decile or now - self._last_t >= self.every_s:
            self._last_decile, self._last_t = decile, now
            self.stream.write(self.line() + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()
