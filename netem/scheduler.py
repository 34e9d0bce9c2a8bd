"""A release scheduler precise to tens of microseconds, for the proxy's delayed packets.

asyncio's and uvloop's timers are millisecond-grained and may fire early, so a
packet due at t would leave up to a millisecond off. Instead, one dedicated
thread keeps a heap of due times and, for the earliest one:

1. sleeps on a condition variable until shortly before the deadline (the
   thread's timer slack is lowered to 1 us with prctl so the kernel does not
   round the wake-up 50 us late; a newly pushed earlier deadline wakes it);
2. spins on `time.monotonic_ns()` for the rest.

How early to wake is measured, not guessed: the thread keeps the last
`OVERSHOOT_WINDOW` overshoots of its timed sleeps (how late the kernel woke it)
and wakes early by their 90th percentile plus a small margin, capped at
`spin_ns`. So the spin lasts about the wake-up jitter of the machine (tens of
microseconds on bare metal) rather than a fixed worst case. On a virtual
machine whose host throttles busy vCPUs, long spins make the tail worse, not
better, which is why the cap is small and configurable.
3. calls the entry's release function, which sends with a plain socket's
   `sendto` (a syscall, safe from any thread; asyncio transports are not).

Steps 1-2 aim at the due time less `lead_ns`, which the caller sets: the time the
kernel's send path takes to hand a datagram to the interface, so that it crosses
there at its due time (netem.send_path learns it from transmit stamps). 0 by default.

A packet that is already due when it is submitted and has nothing due before it
is released inline by the caller, which saves the thread hand-off (tens of
microseconds) on an unimpaired path while keeping release order.

Every entry runs under one lock, so releases never overlap and leave in deadline
order (ties in submission order).

Nothing an entry carries can stop the thread: a due time that is not an integer
number of nanoseconds, or lies more than `MAX_DUE_AHEAD_NS` ahead, is refused at
submission; a release function that raises loses that one packet. Either way the
entry's `on_drop(payload, reason)` is told and the error is counted by reason in
`errors_by_reason`; the thread goes on. Sleeps are capped at `MAX_SLEEP_S`, so no
due time, however far, reaches the condition variable's timeout limit.
"""

from __future__ import annotations

import ctypes
import heapq
import itertools
import logging
import math
import operator
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

ReleaseFn = Callable[[Any, int], None]  # (payload, due_ns) -> None; sends the packet
DropFn = Callable[[Any, str], None]  # (payload, reason) -> None; the packet will not be released

_PR_SET_TIMERSLACK = 29
DEFAULT_SPIN_NS = 200_000  # the most a release may spin
MIN_WAKE_EARLY_NS = 20_000
WAKE_MARGIN_NS = 10_000
OVERSHOOT_WINDOW = 64
# While the release thread waits for the GIL, another thread (reading, the event loop) may hold it
# for up to the interpreter's switch interval (5 ms by default). The proxy lowers
# it so a release is never held up by more than this.
DEFAULT_SWITCH_INTERVAL_S = 50e-6
# Profiles bound each time to an hour; queues behind a slow rate add more, but a
# packet due more than a day ahead is an error of the model, not a delay.
MAX_DUE_AHEAD_NS = 86_400 * 10**9
# The longest single sleep of the release thread: far below threading.TIMEOUT_MAX.
MAX_SLEEP_S = 1.0
# Errors of each reason logged in full before the log thins to one in ERROR_LOG_EVERY.
ERROR_LOG_FIRST = 5
ERROR_LOG_EVERY = 1000


def lower_timer_slack() -> bool:
    """Ask Linux to wake this thread within 1 us of its sleep deadline (default slack 50 us)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        status: int = libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(1000), 0, 0, 0)
        return status == 0
    except (OSError, AttributeError):
        return False


def _as_due_ns(due_ns: Any) -> int | None:
    """`due_ns` as an integer of ns, or None when it is not a finite number."""
    try:
        if isinstance(due_ns, float):
            return int(due_ns) if math.isfinite(due_ns) else None
        return operator.index(due_ns)
    except TypeError:
        return None


class ReleaseScheduler:
    """Runs `release(payload, due_ns)` at `due_ns` (time.monotonic_ns) from its own thread."""

    def __init__(self, spin_ns: int = DEFAULT_SPIN_NS, clock: Callable[[], int] = time.monotonic_ns):
        self.spin_ns = spin_ns
        self.clock = clock
        self._heap: list[tuple[int, int, ReleaseFn, Any, DropFn | None]] = []
        self._tie = itertools.count()
        self._cond = threading.Condition(threading.Lock())
        self._running = False
        self._releasing = False  # the thread has popped entries it has not finished releasing
        self._thread: threading.Thread | None = None
        self.errors_by_reason: Counter[str] = Counter()  # packets lost to errors, by reason
        self._errors_lock = threading.Lock()
        self.wake_early_ns = min(spin_ns, 100_000)  # adapted to measured sleep overshoot
        self.lead_ns = 0  # a release begins this long before its due time (set by the caller)
        self._overshoots_ns: list[int] = []

    # -- lifecycle -------------------------------------------------------------

    @property
    def errors(self) -> int:
        """Packets lost to release errors, all reasons."""
        with self._errors_lock:
            return sum(self.errors_by_reason.values())

    def error_counts(self) -> dict[str, int]:
        """A copy of `errors_by_reason`."""
        with self._errors_lock:
            return dict(self.errors_by_reason)

    def reset_errors(self) -> None:
        """Zero the error counters."""
        with self._errors_lock:
            self.errors_by_reason.clear()

    def count_error(self, reason: str, detail: str = "") -> None:
        """Count (and log, rate-limited, one line) a packet lost to an error; any thread."""
        with self._errors_lock:
            self.errors_by_reason[reason] += 1
            n = self.errors_by_reason[reason]
        if n <= ERROR_LOG_FIRST or n % ERROR_LOG_EVERY == 0:
            log.warning("release error %s (#%d): %s", reason, n, detail)

    def alive(self) -> bool:
        """Whether the release thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Start the release thread (again, should it ever have ended)."""
        if self.alive():
            return
        self._running = True
        self._thread = threading.Thread(target=self._run, name="netem-release", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread; entries still pending are discarded (see `pending()`)."""
        with self._cond:
            self._running = False
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def pending(self) -> int:
        """Entries submitted and not yet released."""
        with self._cond:
            return len(self._heap)

    def idle(self) -> bool:
        """Nothing is queued or being released: a packet sent now by the caller keeps the order.

        Read without the lock (a racy read errs only towards "not idle" for the one caller
        that submits, which is the thread asking).
        """
        return not self._heap and not self._releasing

    # -- submission (any thread) -----------------------------------------------

    def submit(self, due_ns: int, release: ReleaseFn, payload: Any, on_drop: DropFn | None = None) -> None:
        """Release `payload` at `due_ns`; a due time that cannot be met drops it (`on_drop`)."""
        self.submit_many([(due_ns, payload)], release, on_drop)

    def submit_many(
        self, entries: list[tuple[int, Any]], release: ReleaseFn, on_drop: DropFn | None = None
    ) -> None:
        """`submit` each `(due_ns, payload)` in order, under one acquisition of the lock."""
        checked: list[tuple[int, Any]] = []
        for due_ns, payload in entries:
            due = _as_due_ns(due_ns)
            if due is None:
                self._drop(payload, on_drop, "bad_due_time", "not a finite integer of ns")
            else:
                checked.append((due, payload))
        if not checked:
            return
        with self._cond:
            heap = self._heap
            head_ns = heap[0][0] if heap else None
            now_ns = self.clock()
            horizon_ns = now_ns + self.lead_ns  # an entry due by then begins its release now
            for due_ns, payload in checked:
                if due_ns - now_ns > MAX_DUE_AHEAD_NS:
                    self._drop(payload, on_drop, "due_too_far", f"{(due_ns - now_ns) / 1e9:.3g} s ahead")
                elif (not heap or heap[0][0] > due_ns) and due_ns <= horizon_ns:
                    self._call(release, payload, due_ns, on_drop)
                else:
                    heapq.heappush(heap, (due_ns, next(self._tie), release, payload, on_drop))
            if heap and (head_ns is None or heap[0][0] < head_ns):
                self._cond.notify()  # a new earliest deadline: re-plan the sleep

    # -- release thread ----------------------------------------------------------

    def _drop(self, payload: Any, on_drop: DropFn | None, reason: str, detail: str) -> None:
        self.count_error(reason, detail)
        if on_drop is not None:
            try:
                on_drop(payload, reason)
            except Exception as exc:  # accounting must not kill the thread either
                self.count_error("drop_raised", f"{type(exc).__name__}: {exc}")

    def _call(self, release: ReleaseFn, payload: Any, due_ns: int, on_drop: DropFn | None) -> None:
        try:
            release(payload, due_ns)
        except Exception as exc:  # a release must never kill the thread
            self._drop(payload, on_drop, "release_raised", f"{type(exc).__name__}: {exc}")

    def _learn_overshoot(self, overshoot_ns: int) -> None:
        samples = self._overshoots_ns
        samples.append(overshoot_ns)
        if len(samples) >= OVERSHOOT_WINDOW:
            p90_ns = sorted(samples)[int(0.9 * len(samples))]
            self.wake_early_ns = max(0, min(self.spin_ns, max(MIN_WAKE_EARLY_NS, p90_ns + WAKE_MARGIN_NS)))
            samples.clear()

    def _run(self) -> None:
        lower_timer_slack()
        while True:
            try:
                self._serve_heap()
                return
            except Exception as exc:  # whatever went wrong, the head entry goes and the thread stays
                with self._cond:
                    head = heapq.heappop(self._heap) if self._heap else None
                detail = f"{type(exc).__name__}: {exc}"
                if head is None:
                    self.count_error("scheduler_error", detail)
                else:
                    self._drop(head[3], head[4], "scheduler_error", detail)

    def _serve_heap(self) -> None:
        clock, heap, cond = self.clock, self._heap, self._cond
        cond.acquire()
        try:
            while self._running:
                if not heap:
                    cond.wait(0.5)
                    continue
                lead_ns = self.lead_ns
                begin_ns = heap[0][0] - lead_ns  # when the head's release begins
                now_ns = clock()
                remaining_ns = begin_ns - now_ns
                if remaining_ns > self.wake_early_ns:
                    planned_wake_ns = begin_ns - self.wake_early_ns
                    sleep_s = (planned_wake_ns - now_ns) / 1e9
                    if sleep_s > MAX_SLEEP_S:
                        cond.wait(MAX_SLEEP_S)  # a long wait in steps, re-planned each time
                    elif not cond.wait(sleep_s):
                        self._learn_overshoot(clock() - planned_wake_ns)
                    continue  # the head may have changed while asleep
                if remaining_ns > 0:
                    cond.release()  # spin without the lock so submitters are not blocked
                    try:
                        while clock() < begin_ns:
                            pass
                    finally:
                        cond.acquire()
                    # Straight on to the release: another turn of the loop costs µs of the
                    # precision the spin bought (an entry added meanwhile is in the heap too).
                horizon_ns = clock() + lead_ns
                self._releasing = True
                try:
                    while heap and heap[0][0] <= horizon_ns:
                        entry_due_ns, _, release, payload, on_drop = heapq.heappop(heap)
                        self._call(release, payload, entry_due_ns, on_drop)
                finally:
                    self._releasing = False
        finally:
            cond.release()
