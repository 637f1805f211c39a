"""Where sweep runs execute: a local process pool, or a Dask cluster; and the dispatch loop.

Both backends take the same :class:`~hil.sweep.run.RunTask` and give back the same
:class:`~hil.sweep.run.RunResult`; :func:`dispatch` keeps each backend's slots busy, hands
results over as they finish and isolates what a run can do to its worker:

* a run that raises is a failed result already (``sweep_run.execute`` catches it);
* a run past its wall-clock budget stops itself (``--run-timeout``, checked every 64 ticks);
  one that does not return at all (hung in native code) is given up after the *backstop*
  (2 x the timeout + 10 s): on the local pool its worker processes are killed and the pool
  restarted, the other runs in flight are run again;
* a local worker process that dies (a crash in native code, the OOM killer) breaks the whole
  pool, so every run in flight is suspect: the pool is restarted and the suspects are run
  again one at a time; the one that kills its worker alone is recorded as failed. Dask
  reschedules a lost task by itself and reports ``KilledWorker`` after repeated losses.

The local pool starts its workers with the ``forkserver`` method (``spawn`` where there is
none), never plain ``fork``: the workers then never inherit the parent's threads or
Pinocchio/BLAS state, and the forkserver has the simulation modules imported once.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import signal
import time
import uuid
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Callable

from hil.errors import UserError
from hil.sweep.run import RunResult, RunTask, describe, execute, worker_info

PRELOAD = ["hil.sweep.run", "hil.runners.inprocess", "hil.scenarios.assemble", "hil.sweep.warm"]
POLL_S = 0.2
INSTALL_HINT = ("pip install 'hil-workbench[cluster]' (in a checkout: pip install '.[cluster]')")


def default_workers() -> int:
    """The cores this process may run on (its affinity mask), else the core count."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def backstop_s(timeout_s: float | None) -> float | None:
    return None if not timeout_s else 2.0 * timeout_s + 10.0


class WorkerLost(Exception):
    """The process running a task died before it returned a result."""


# ---------------------------------------------------------------- local pool
def _worker_init() -> None:
    # Ctrl-C reaches the whole process group; the parent alone decides what to do with it
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _context(method: str | None) -> multiprocessing.context.BaseContext:
    methods = multiprocessing.get_all_start_methods()
    if method is None:
        method = "forkserver" if "forkserver" in methods else "spawn"
    if method not in methods:
        raise UserError(f"start method {method!r} is not available here; use one of "
                        f"{', '.join(methods)}")
    ctx = multiprocessing.get_context(method)
    if method == "forkserver":
        ctx.set_forkserver_preload(PRELOAD)
    return ctx


class LocalPool:
    """``workers`` processes of this machine (``concurrent.futures.ProcessPoolExecutor``)."""

    def __init__(self, workers: int, method: str | None = None) -> None:
        if workers < 1:
            raise UserError(f"--workers {workers}: expected at least 1")
        self.workers = workers
        self.ctx = _context(method)
        self.method = self.ctx.get_start_method()
        self.pool = self._new()

    def _new(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self.workers, mp_context=self.ctx, initializer=_worker_init)

    def describe(self) -> str:
        return (f"a local pool of {self.workers} worker process{'es' if self.workers > 1 else ''} "
                f"({self.method})")

    def slots(self) -> int:
        return self.workers

    def submit(self, task: RunTask):
        return self.pool.submit(execute, task)

    def result(self, fut) -> RunResult:
        try:
            return fut.result()
        except BrokenProcessPool as exc:
            raise WorkerLost(str(exc) or "the worker process died") from None

    def abandon(self, fut) -> bool:
        """Give up a hung run: the pool cannot stop one worker, so it restarts (True: every
        other run in flight is lost too)."""
        self.reset()
        return True

    def reset(self) -> None:
        self._kill()
        self.pool = self._new()

    def _kill(self) -> None:
        pool = self.pool
        kill = getattr(pool, "kill_workers", None)  # Python >= 3.14
        if kill is not None:  # pragma: no cover - newer Pythons
            kill()
            pool.shutdown(wait=True, cancel_futures=True)
            return
        procs = list((getattr(pool, "_processes", None) or {}).values())
        for p in procs:
            if p.is_alive():
                p.kill()
        pool.shutdown(wait=True, cancel_futures=True)
        for p in procs:
            p.join(timeout=5)

    def close(self, kill: bool = False) -> None:
        if kill:
            self._kill()
        else:
            self.pool.shutdown(wait=True)


# ---------------------------------------------------------------- Dask
def _distributed():
    try:
        import distributed
    except ImportError:
        raise UserError("--dask needs Dask's distributed package, which is not installed: "
                        + INSTALL_HINT) from None
    return distributed


class DaskCluster:
    """An existing Dask scheduler (``tcp://host:8786``), or ``local``: a LocalCluster of
    ``workers`` single-threaded worker processes started here. The workers need this package
    installed (the same version); that is checked before anything is submitted."""

    def __init__(self, address: str, workers: int, *, connect_timeout_s: float = 10.0,
                 workers_timeout_s: float = 60.0) -> None:
        distributed = _distributed()
        import logging
        self.cluster = None
        self.address = address
        if address == "local":
            self.cluster = distributed.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True,
                dashboard_address=None, silence_logs=logging.ERROR)
            address = self.cluster.scheduler_address
        try:
            self.client = distributed.Client(address, timeout=connect_timeout_s)
        except (OSError, TimeoutError, ValueError) as exc:
            self._close_cluster()
            raise UserError(f"cannot reach the Dask scheduler at {address!r}: "
                            f"{' '.join(str(exc).split()) or type(exc).__name__}; is it running "
                            "(dask scheduler) and reachable from here?") from None
        try:
            self.client.wait_for_workers(1, timeout=workers_timeout_s)
        except (TimeoutError, OSError):
            self.close()
            raise UserError(f"the Dask scheduler at {address!r} has no workers after "
                            f"{workers_timeout_s:g} s; start some (dask worker {address})") from None
        self._check_workers()
        self.token = uuid.uuid4().hex[:8]

    def _check_workers(self) -> None:
        from hil import __version__
        try:
            info = self.client.run(worker_info)
        except Exception as exc:  # noqa: BLE001 - whatever the workers say, say it once
            self.close()
            raise UserError(f"the Dask workers cannot run hil sweeps ({describe(exc)}); install "
                            f"this package on every worker: pip install hil-workbench=={__version__}") from None
        wrong = {w: i["hil"] for w, i in info.items() if i.get("hil") != __version__}
        if wrong:
            self.close()
            w, v = next(iter(wrong.items()))
            raise UserError(f"Dask worker {w} runs hil {v}, this is hil {__version__}; install "
                            f"the same version on every worker ({len(wrong)} differ)")

    def describe(self) -> str:
        n = sum(self.client.nthreads().values())
        where = "a local Dask cluster" if self.cluster is not None else f"the Dask cluster at {self.address}"
        return f"{where} ({n} worker thread{'s' if n != 1 else ''})"

    def slots(self) -> int:
        # two per worker thread: the next run is already there when one finishes
        return max(1, 2 * sum(self.client.nthreads().values()))

    def submit(self, task: RunTask):
        return self.client.submit(execute, task, key=f"hil-sweep-{self.token}-run{task.run_id}",
                                  pure=False)

    def result(self, fut) -> RunResult:
        return fut.result()

    def abandon(self, fut) -> bool:
        fut.cancel()
        return False

    def reset(self) -> None:
        pass

    def _close_cluster(self) -> None:
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None

    def close(self, kill: bool = False) -> None:
        try:
            self.client.close()
        finally:
            self._close_cluster()


# ---------------------------------------------------------------- dispatch
def dispatch(backend, tasks: list[RunTask], on_result: Callable[[RunResult], None], *,
             backstop: float | None = None, on_poll: Callable[[], None] | None = None) -> None:
    """Run every task on the backend; ``on_result`` gets each result as it arrives.

    Returns when every task has a result. KeyboardInterrupt propagates (the caller closes the
    backend with ``kill=True``).
    """
    done_q: queue.SimpleQueue = queue.SimpleQueue()
    pending = deque(tasks)
    suspects: deque[RunTask] = deque()
    inflight: dict = {}   # future -> (task, submitted at, isolated)
    broken = False

    def submit(task: RunTask, isolated: bool) -> None:
        fut = backend.submit(task)
        inflight[fut] = (task, time.monotonic(), isolated)
        fut.add_done_callback(done_q.put)

    while pending or suspects or inflight:
        if broken and not inflight:
            backend.reset()
            broken = False
        if not broken:
            if suspects:
                if not inflight:
                    submit(suspects.popleft(), True)
            else:
                while pending and len(inflight) < backend.slots():
                    submit(pending.popleft(), False)
        ready = []
        try:
            ready.append(done_q.get(timeout=POLL_S))
            while True:
                ready.append(done_q.get_nowait())
        except queue.Empty:
            pass
        for fut in ready:
            if fut not in inflight:
                continue  # given up earlier
            task, _, isolated = inflight.pop(fut)
            try:
                res = backend.result(fut)
            except WorkerLost as exc:
                broken = True
                if isolated:
                    on_result(RunResult(task.run_id, "failed", "the worker process died while "
                                        f"running it, on its own ({exc})"))
                else:
                    suspects.append(task)
                continue
            except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker, a pickling error
                res = RunResult(task.run_id, "failed", describe(exc))
            on_result(res)
        if backstop is not None:
            now = time.monotonic()
            for fut, (task, t0, _) in list(inflight.items()):
                if fut in inflight and now - t0 > backstop:
                    del inflight[fut]
                    on_result(RunResult(task.run_id, "failed", f"timed out: no result after "
                                        f"{backstop:g} s; its worker was stopped", now - t0))
                    if backend.abandon(fut):
                        for other, (t, _, iso) in list(inflight.items()):
                            (suspects if iso else pending).appendleft(t)
                        inflight.clear()
        if on_poll is not None:
            on_poll()
