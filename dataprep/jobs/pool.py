"""The local executor: worker processes that each render one shard at a time, and a parent that
knows, for every worker, which shard, scan and view it is on.

Why not ``concurrent.futures.ProcessPoolExecutor``: when one of its workers dies (the kernel's
OOM killer, a segfault in native code), every pending task of the pool fails with
``BrokenProcessPool`` and nothing says which task killed it, so one bad scan cost a whole batch of
shards, on every resume. Here each worker tells the parent over its own pipe what it is about to
do (``progress`` messages, sent before the work starts: a message in a pipe outlives its sender),
so a death is charged to the scan being rendered:

- the first death on a scan re-runs its shard in a fresh worker (a kill from outside, or an OOM
  kill caused by a neighbour, should not cost a good scan);
- the second is final: the scan becomes a failure of its shard with the reason ("worker killed by
  signal 9 while rendering scan X view 3: likely out of memory ..."), and the shard is rendered
  again without it, so its other scans are kept and the job ends with a manifest;
- a death outside any scan (start-up, writing) retries the shard once, then reports it broken
  (no record, so the next run tries again).

Workers ignore SIGINT and SIGTERM: Ctrl-C in a terminal reaches the whole process group, and a
worker that died of it would look like a scan's death. The parent decides: it kills its workers
(SIGKILL, so the job stops at once) and lets the interruption propagate. A worker also dies with
its parent (PR_SET_PDEATHSIG), so a kill -9 of the job leaves no orphans writing into ``out``.

Workers are recycled after ``per_child`` shards (a fresh process), because long Mitsuba jobs have
been reported to creep in memory (mitsuba3 #1890, #1533).
"""
from __future__ import annotations

import collections
import ctypes
import multiprocessing
import multiprocessing.connection
import resource
import signal
import traceback
from dataclasses import dataclass, field

# Deaths by these signals are not charged to a scan: they come from outside (a user, a scheduler).
EXTERNAL_SIGNALS = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT}
DEATHS_BEFORE_FAILURE = 2
START_FAILURES_BEFORE_ERROR = 3


class WorkersCannotStart(RuntimeError):
    """Worker processes die before rendering anything (a broken installation, not a scan)."""


@dataclass
class ShardRun:
    """One shard to render, and the scans already known to kill a worker (scan id -> reason)."""

    shard: object
    args: tuple
    failed: dict = field(default_factory=dict)
    deaths: collections.Counter = field(default_factory=collections.Counter)   # scan id (or None) -> deaths


@dataclass
class Broken:
    """A shard that could not be rendered for a reason that is not one scan's (no record)."""

    reason: str


def death_reason(exitcode: int) -> str:
    """What a worker's exit code says, in words a user can act on."""
    if exitcode is None:
        return "worker vanished"
    if exitcode >= 0:
        return f"worker exited with status {exitcode}"
    number = -exitcode
    try:
        name = signal.Signals(number).name
    except ValueError:
        name = f"signal {number}"
    why = {signal.SIGKILL: "likely out of memory (the kernel's OOM killer sends SIGKILL)",
           signal.SIGSEGV: "a crash in native code (segmentation fault)",
           signal.SIGBUS: "a crash in native code (bus error)",
           signal.SIGABRT: "aborted in native code (often an allocation over the worker memory limit)"}.get(number)
    return f"worker killed by signal {number} ({name})" + (f": {why}" if why else "")


def init_worker(threads: int, memory_limit: int | None = None) -> None:
    """Worker process set-up (local pool and Ray tasks): die with the parent (a kill -9 of the job
    must not leave orphans writing into ``out``), hold to the memory limit, load Mitsuba and share
    the cores with the other workers."""
    try:
        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    if memory_limit:
        # RLIMIT_DATA, not RLIMIT_AS: Dr.Jit/LLVM reserve ~0.9 GB of address space they never touch
        # (a 64 px render needs RLIMIT_AS >= 1.2 GB but only ~0.3 GB of RLIMIT_DATA); since Linux 4.7
        # RLIMIT_DATA counts private writable mappings, so numpy's large arrays are refused with a
        # MemoryError (a clean scan failure) instead of growing until the OOM killer strikes.
        resource.setrlimit(resource.RLIMIT_DATA, (memory_limit, memory_limit))
    from dataprep.variant import mitsuba
    mitsuba()
    import drjit as dr
    dr.set_thread_count(max(1, threads))


def _worker_main(conn, threads: int, memory_limit: int | None) -> None:
    """A worker process: render the shards the parent sends until it sends None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    init_worker(threads, memory_limit)
    from dataprep.jobs.worker import OutputError, render_shard
    conn.send(("ready",))
    while True:
        message = conn.recv()
        if message is None:
            return
        job, run_shard, args, failed = message

        def progress(scan_id, view_index=None, estimate=None, name=run_shard.name):
            conn.send(("progress", name, scan_id, view_index, estimate))

        try:
            record = render_shard(job, run_shard, *args, progress=progress, failed=failed)
        except OutputError as error:
            conn.send(("output_error", run_shard.name, str(error)))
            continue
        except Exception as error:  # noqa: BLE001 - reported to the parent, which decides
            conn.send(("error", run_shard.name, f"{type(error).__name__}: {error}",
                       "".join(traceback.format_exception(error))))
            continue
        conn.send(("done", run_shard.name, record))


class _Slot:
    """One worker process, the shard it holds and the last thing it said it was doing."""

    def __init__(self, context, threads: int, memory_limit: int | None):
        self.conn, child = context.Pipe(duplex=True)
        self.process = context.Process(target=_worker_main, args=(child, threads, memory_limit), daemon=True)
        self.process.start()
        child.close()
        self.run: ShardRun | None = None
        self.where: tuple = (None, None, None)     # scan id, view index, estimate
        self.shards_done = 0
        self.ready = False

    def send(self, job, run: ShardRun) -> None:
        self.run, self.where = run, (None, None, None)
        self.conn.send((job, run.shard, run.args, dict(run.failed)))

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join()
        self.conn.close()


def _where(slot: _Slot, reason: str) -> str:
    scan_id, view, estimate = slot.where
    text = f"{reason} while rendering scan {scan_id}" + (f" view {view}" if view is not None else "")
    if estimate:
        from dataprep.format.sizes import format_bytes
        text += f"; its estimated need was {format_bytes(estimate)}"
    return text


class OutputFailed(RuntimeError):
    """Writing into the output folder failed (a full disk, a read-only folder): stop the job."""


def run_local(job, runs: list[ShardRun], workers: int, per_child: int, threads: int, memory_limit: int | None):
    """Yield (shard, record or Broken) as shards finish; OutputFailed stops the job at once."""
    context = multiprocessing.get_context("spawn")  # never fork a process that holds Dr.Jit state
    queue = collections.deque(runs)
    slots: list[_Slot] = []
    start_failures = 0
    try:
        while queue or any(s.run is not None for s in slots):
            # Retire workers that did their share, start new ones, hand out shards.
            for slot in [s for s in slots if s.run is None and s.shards_done >= per_child]:
                slot.conn.send(None)
                slot.process.join()
                slots.remove(slot)
            while len(slots) < min(workers, len(queue) + sum(s.run is not None for s in slots)):
                slots.append(_Slot(context, threads, memory_limit))
            for slot in slots:
                if slot.run is None and slot.ready and queue:
                    slot.send(job, queue.popleft())
            waitables = {s.conn: s for s in slots} | {s.process.sentinel: s for s in slots}
            for ready in multiprocessing.connection.wait(list(waitables)):
                slot = waitables[ready]
                if slot not in slots:
                    continue
                if ready is slot.conn or slot.conn.poll():
                    try:
                        while slot.conn.poll():
                            message = slot.conn.recv()
                            result = _handle(slot, message)
                            if result is not None:
                                yield result
                        continue
                    except (EOFError, OSError):
                        pass          # the pipe closed: the worker died, handled below
                slot.process.join(timeout=5)
                if slot.process.is_alive():
                    continue
                slots.remove(slot)
                slot.conn.close()
                outcome = _death(slot, queue)
                if outcome == "start":
                    start_failures += 1
                    if start_failures >= START_FAILURES_BEFORE_ERROR:
                        raise WorkersCannotStart(f"worker processes die before rendering anything "
                                                 f"({death_reason(slot.process.exitcode)}), {start_failures} times")
                elif outcome is not None:
                    yield outcome
    finally:
        for slot in slots:
            slot.kill()


def _handle(slot: _Slot, message: tuple):
    kind = message[0]
    if kind == "ready":
        slot.ready = True
        return None
    if kind == "progress":
        slot.where = message[2:]
        return None
    run, slot.run = slot.run, None
    slot.shards_done += 1
    if kind == "done":
        return run.shard, message[2]
    if kind == "output_error":
        raise OutputFailed(message[2])
    return run.shard, Broken(message[2])


def _death(slot: _Slot, queue: collections.deque):
    """Charge a dead worker's death to its scan; requeue or give up. Returns what to yield."""
    run, exitcode = slot.run, slot.process.exitcode
    if run is None:
        return "start" if not slot.ready else None
    reason = death_reason(exitcode)
    scan_id = slot.where[0]
    external = exitcode is not None and exitcode < 0 and -exitcode in EXTERNAL_SIGNALS
    run.deaths[scan_id] += 1
    if run.deaths[scan_id] < DEATHS_BEFORE_FAILURE or external and run.deaths[scan_id] < 2 * DEATHS_BEFORE_FAILURE:
        queue.appendleft(run)            # once more, in a fresh worker
        return None
    if scan_id is None:
        return run.shard, Broken(f"{reason} (outside any scan, {run.deaths[scan_id]} times)")
    run.failed[scan_id] = _where(slot, reason) + f" ({run.deaths[scan_id]} times)"
    queue.appendleft(run)                # the shard's other scans are rendered again
    return None
