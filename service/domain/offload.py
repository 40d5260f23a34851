"""The one seam for work that leaves the serving thread: `await offload.run(task, *args)` runs
`task(context, *args)`, then `close()`. Behind it, a pool of spawned processes, each with its own
interpreter lock and its own context (`make_context(*args)` run once as it starts: its model and
store connection), or, with no processes configured, threads of this one that share the context
given. Nothing else branches on which.

A pool that breaks (a child killed: kill -9, the OOM killer, a native crash) or whose task runs past
its deadline (a hung child, killed for it) is replaced at once by a warm spare started beside it
(FASTADAPT_ADAPT_SPARE), and a new spare is made in the background; the calls the broken pool had
accepted answer `Restarting` (503 with Retry-After) instead of waiting on it, and so does every
call while no pool can take it (no spare, or a second failure before the new spare is warm). The
keeper also looks at both pools' processes every WATCH_S, so a dead spare, or an active pool that
died while idle, is replaced before a call needs it.
Calls beyond `queue_limit` in flight answer `Busy` (503) rather than queueing their bodies in
memory without bound.

Why not loky's reusable executor: the standard pool already notices a dead child at once
(BrokenProcessPool); what it lacks is the replacement, a deadline and a bound, a few lines here,
while loky would add a dependency and its own pickling without a per-task deadline either."""

import asyncio
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, InvalidStateError, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Generic, TypeVar

from service.errors import Busy, Restarting

log = logging.getLogger("fastadapt")
SUPERVISOR = "FA_SUPERVISOR_PID"  # set by `serve --workers N` for its server processes
WATCH_S = 0.25  # how often the keeper looks at the processes of the pool and of its spare
DRAIN_S = 2.0  # how long a killed pool's manager thread may take to answer its calls
C = TypeVar("C")  # what the tasks work with
_context: Any = None  # a process's, made by its `make_context` as the process starts


class Offload(Generic[C]):
    def __init__(
        self,
        processes: int,
        make_context: Callable[..., C] | None = None,
        context_args: tuple = (),
        context: C | None = None,  # the threads' (no processes)
        deadline_s: float = 120.0,
        queue_limit: int = 64,
        on_restart: Callable[[str], None] = lambda why: None,
        on_busy: Callable[[], None] = lambda: None,
        spare: bool = True,
        name: str = "adapt processes",  # what they are, in errors and logs
    ):
        self.processes, self.deadline_s, self.queue_limit, self.name = processes, deadline_s, queue_limit, name
        self._make_context, self._context_args, self._context = make_context, context_args, context
        self._on_restart, self._on_busy, self._keep_spare = on_restart, on_busy, spare
        self._pool: ProcessPoolExecutor | None = None
        self._spare: ProcessPoolExecutor | None = None
        self._dead: list[ProcessPoolExecutor] = []  # pools to kill, in the keeper's thread
        self._calls: dict[ProcessPoolExecutor, set[Future]] = {}  # each pool's calls not answered yet
        self._generation = 0  # which pool a call was handed to: only the first to see it fail replaces it
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = False
        self.in_flight = 0
        self.restarting: str | None = None  # why, while no pool can take calls
        if processes:
            self._pool = self._new_pool()
            # Every pool after the first is made by one thread that lives as long as the seam: the
            # processes' parent-death signal follows the thread that started them, not the process.
            self._keeper = threading.Thread(target=self._keep, name="fastadapt-offload", daemon=True)
            self._keeper.start()
            self._wake.set()

    def _new_pool(self) -> ProcessPoolExecutor:
        """A pool whose every process has started and run its initializer."""
        pool = ProcessPoolExecutor(
            self.processes,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_install,
            initargs=(self._make_context, self._context_args),
        )
        try:
            for f in [pool.submit(_ready) for _ in range(self.processes)]:
                f.result(timeout=120)
        except BaseException:
            _kill(pool)
            raise
        return pool

    async def run(self, task: Callable[..., Any], *args: Any) -> Any:
        """task(context, *args) off the serving thread; its exceptions are raised here as they were raised."""
        if self.restarting:
            raise Restarting(self.restarting, name=self.name)
        if self.in_flight >= self.queue_limit:
            self._on_busy()
            raise Busy(self.queue_limit, self.name)
        self.in_flight += 1
        try:
            if not self.processes:  # threads cannot be killed: no deadline there
                return await asyncio.get_running_loop().run_in_executor(None, task, self._context, *args)
            pool, generation = self._pool, self._generation
            if pool is None:  # replaced by the keeper's watch since the check above
                raise Restarting(self.restarting or "a process died", name=self.name)
            call = None
            try:
                call = pool.submit(_call, task, args)
                self._track(pool, call)
                return await asyncio.wait_for(asyncio.wrap_future(call), self.deadline_s)
            except BrokenProcessPool:
                why = "a process died"
            except TimeoutError:
                why = f"a task ran past {self.deadline_s:g} s"
            except RuntimeError as e:  # submitted to a pool shut down for its replacement
                if "shutdown" not in str(e):
                    raise
                why = "a process died"
            except asyncio.CancelledError:
                current = asyncio.current_task()
                if current is not None and current.cancelling():
                    raise  # this call itself is cancelled: its client left, or the server stops
                why = "the pool it waited for was replaced"  # a queued call of a killed pool
            self._replace(generation, why)
            # A call still queued when it failed was cancelled there and never ran; one handed to a
            # process may have done its work.
            raise Restarting(why, started=call is not None and not call.cancelled(), name=self.name)
        finally:
            self.in_flight -= 1

    def _replace(self, generation: int, why: str) -> None:
        """Swap in the warm spare (or, without one, answer Restarting until the keeper has made a
        pool); the broken or hung pool is killed. A second failure of one pool replaces nothing more."""
        with self._lock:
            if generation != self._generation or self._closed:
                return
            self._generation += 1
            if self._pool is not None:
                self._dead.append(self._pool)
            self._pool, self._spare = self._spare, None
            if self._pool is None:
                self.restarting = why
        log.error("%s: %s; %s", self.name, why, "the spare took over" if self._pool else "starting new ones")
        self._on_restart(why)
        self._wake.set()

    def _keep(self) -> None:
        """Kills the pools replaced, makes a pool when none can take calls, keeps a spare, and
        watches both pools' processes: a dead one is replaced before a call trips over it."""
        while True:
            self._wake.wait(WATCH_S)
            self._wake.clear()
            if not self._closed:
                self._watch()
            with self._lock:
                dead, self._dead = self._dead, []
            for pool in dead:
                # Its manager thread answers the pool's calls as it ends (typeshed has it mistyped).
                manager: threading.Thread | None = getattr(pool, "_executor_manager_thread", None)
                _kill(pool)
                if manager is not None:
                    manager.join(DRAIN_S)
                self._fail_calls_of(pool)
            if self._closed:
                return
            try:
                if self._pool is None:
                    t0 = time.perf_counter()
                    pool = self._new_pool()
                    with self._lock:
                        self._pool, self.restarting = pool, None
                    log.warning("%s back after %.2f s", self.name, time.perf_counter() - t0)
                if self._spare is None and self._keep_spare:
                    spare = self._new_pool()
                    with self._lock:
                        if self._closed:
                            self._dead.append(spare)
                        else:
                            self._spare = spare
            except Exception as e:  # a process that cannot start (yet): try again rather than stay broken
                log.error("%s could not start (%s); retrying", self.name, e)
                time.sleep(1.0)
                self._wake.set()

    def _track(self, pool: ProcessPoolExecutor, call: Future) -> None:
        with self._lock:
            self._calls.setdefault(pool, set()).add(call)
        call.add_done_callback(lambda done: self._untrack(pool, done))

    def _untrack(self, pool: ProcessPoolExecutor, call: Future) -> None:
        with self._lock:
            self._calls.get(pool, set()).discard(call)

    def _fail_calls_of(self, pool: ProcessPoolExecutor) -> None:
        """The calls a killed pool left unanswered once its manager thread ended (or DRAIN_S passed)
        fail as a broken pool's do. The standard pool answers them itself, but not always when a
        child dies as the pool shuts down: under load, two /predict/batch calls of a killed pool
        hung until the server stopped."""
        with self._lock:
            calls = self._calls.pop(pool, set())
        for call in calls:
            try:
                call.set_exception(BrokenProcessPool("the pool was killed"))
            except InvalidStateError:  # answered meanwhile
                pass

    def _watch(self) -> None:
        with self._lock:
            pool, generation = self._pool, self._generation
            spare = self._spare
            spare_died = spare is not None and not _alive(spare)
            if spare is not None and spare_died:
                self._dead.append(spare)
                self._spare = None
        if spare_died:
            log.error("%s: the spare died; starting a new one", self.name)
            self._on_restart("the spare died")
        if pool is not None and not _alive(pool):
            self._replace(generation, "a process died")

    @property
    def spare_ready(self) -> bool:
        return self._spare is not None

    def pids(self) -> list[int]:
        pool = self._pool
        return sorted(pool._processes) if pool is not None and pool._processes else []

    def close(self) -> None:
        """After the calls in flight; the spare and the pools replaced are killed."""
        if not self.processes:
            return
        with self._lock:
            self._closed = True
            pool, spare = self._pool, self._spare
            if spare is not None:
                self._dead.append(spare)
        self._wake.set()
        self._keeper.join(130)
        if pool is not None:
            pool.shutdown(wait=True)


def _install(make_context: Callable | None, args: tuple) -> None:
    global _context
    _context = make_context(*args) if make_context is not None else None


def _call(task: Callable, args: tuple):
    return task(_context, *args)


def _ready() -> bool:
    return True


def _alive(pool: ProcessPoolExecutor) -> bool:
    return all(p.is_alive() for p in list((pool._processes or {}).values()))


def _kill(pool: ProcessPoolExecutor) -> None:
    """End every process of `pool` now (a hung one never returns) and drop its queued calls."""
    for p in list((pool._processes or {}).values()):
        if p.is_alive():
            p.kill()
    pool.shutdown(wait=False, cancel_futures=True)


def die_with(parent: int) -> None:
    """End this process when `parent` ends, however it ends (kill -9 included): the kernel's
    parent-death signal, and a watchdog on the parent's pid in case the parent died before that
    was set. Nothing of a server outlives it to hold the store or the memory: its adapt processes
    call this, and so do the server processes of `serve --workers N` (on their supervisor)."""
    import ctypes
    import signal

    libc = ctypes.CDLL(None, use_errno=True)
    if hasattr(libc, "prctl"):  # Linux; elsewhere the watchdog alone
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="fastadapt-watchdog", daemon=True).start()
