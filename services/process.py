"""What every service process sets once, at its start: torch's threads, the C heap's policy, and
how it stops.

`init_process` is called first thing by each composition root (`structrl serve`, `structrl awac`)
and by each Ray actor's constructor (rollout worker, PPO learner, evaluator: Ray starts each in a
process of its own), never by library code, which leaves the process's settings alone. The
inference engine's model thread also sets its own count: torch keeps that count per thread.

It also tells glibc's malloc to keep freed memory (`keep_freed_memory`): torch's CPU tensors come
from malloc, and a training step allocates and frees the same megabytes every step. With glibc's
defaults a large block is mapped fresh on each allocation, or the heap is trimmed back when the
step's tensors are freed, so the next step pays a page fault for every 4 KiB it writes (on a
2-vCPU VM ~600-1500 faults and 2-5 ms of an 18-30 ms AWAC critic update). Keeping blocks below
32 MiB in the heap and not trimming it below 128 MiB free makes them reused instead; the cost is
that a process holds on to up to 128 MiB it freed.

`stop_on_signals` is how a command stops when asked to: SIGTERM (systemd, `docker stop`,
`structrl stack down`, a supervisor) and SIGINT (Ctrl-C) both raise `Stopped` in the main thread,
so every `with` and `finally` on the way out runs and the command stops what it started (a local
redis-server with SHUTDOWN, a local Ray, its actors) before it exits; `structrl` then exits with
status 0. Python's default for SIGTERM ends the process on the spot, leaving its children behind.

`Stopped` is a KeyboardInterrupt: code that treats Ctrl-C specially treats SIGTERM the same way.
Ray's `ray.get`, for one, turns an exception raised by a signal handler while it waits into a
plain KeyboardInterrupt (anything else comes out as a SystemError when the wait ends), so a
caller that needs the signal reads it from `StopSignals.signum`.

A loop that must not be cut mid-step (an optimiser update, a robot's action chunk) runs inside
`StopSignals.deferred()`: there the first signal only records the request, the loop polls
`requested` and finishes the step (and a checkpoint) before it stops; a second signal stops at
once. Once `Stopped` is on its way out, further signals are ignored, so the clean-up they would
interrupt runs to its end (SIGKILL still ends the process); clean-up after an ordinary end runs
inside `StopSignals.shielded()` for the same reason.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import threading
from collections.abc import Iterator

import torch

SIGNALS = (signal.SIGTERM, signal.SIGINT)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD = 32 << 20  # glibc's largest allowed value on 64-bit systems
TRIM_THRESHOLD = 128 << 20


def init_process(*, torch_threads: int) -> None:
    """Use `torch_threads` threads for torch's CPU kernels in this process (1 for the small policy:
    several processes share the cores) and keep freed memory in the C heap (`keep_freed_memory`)."""
    if torch_threads < 1:
        raise ValueError(f"torch_threads must be >= 1, got {torch_threads}")
    torch.set_num_threads(torch_threads)
    keep_freed_memory()


def keep_freed_memory() -> bool:
    """glibc: serve blocks below MMAP_THRESHOLD from the heap and trim it only past TRIM_THRESHOLD
    free (see the module's docstring). False, changing nothing, where the C library has no
    mallopt (macOS, Windows)."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))


class Stopped(KeyboardInterrupt):
    """A requested stop: `signum` (SIGTERM or SIGINT) arrived."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


def _say(message: str) -> None:
    # os.write, not print: a handler may run while the main thread is inside a write to stderr
    with contextlib.suppress(OSError):
        os.write(2, f"{message}\n".encode())


class StopSignals:
    """The stop request of one process (see the module's docstring); made by `stop_on_signals`.

    One made directly, not installed, is never requested: a stand-in for callers that run a
    loop outside a command (tests, a notebook).
    """

    def __init__(self) -> None:
        self.signum: int | None = None  # the first stop signal received
        self._deferring = 0
        self._shielding = 0
        self._raised = False

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str | None:
        """The signal's name ("SIGTERM"), or None before one arrived."""
        return None if self.signum is None else signal.Signals(self.signum).name

    @contextlib.contextmanager
    def deferred(self) -> Iterator[StopSignals]:
        """Within the block the first signal only sets `requested`; a second raises `Stopped`."""
        self._deferring += 1
        try:
            yield self
        finally:
            self._deferring -= 1

    @contextlib.contextmanager
    def shielded(self) -> Iterator[StopSignals]:
        """Within the block no signal raises (the first is recorded): clean-up that must run to its end."""
        self._shielding += 1
        try:
            yield self
        finally:
            self._shielding -= 1

    def check(self) -> None:
        """Raise `Stopped` if a stop was requested: after a deferred loop has finished its step, or
        after a call that swallows the handler's (uvicorn.run returns on a KeyboardInterrupt)."""
        if self.signum is not None:
            self._raised = True
            raise Stopped(self.signum)

    def handle(self, signum: int, _frame) -> None:
        """The signal handler."""
        name = signal.Signals(signum).name
        if self._raised or self._shielding:
            self.signum = self.signum or signum
            _say(f"{name}: already stopping (SIGKILL ends the process at once, leaving what it started)")
            return
        if self.signum is None:
            self.signum = signum
            if self._deferring:
                _say(f"{name}: stopping after the current step ({name} again to stop now)")
                return
        self._raised = True
        raise Stopped(self.signum)


_active: StopSignals | None = None  # the installed one: signal handlers are per process, so is this


@contextlib.contextmanager
def stop_on_signals() -> Iterator[StopSignals]:
    """Within the block SIGTERM and SIGINT raise `Stopped` in the main thread (outside it, or
    nested in another such block, the handlers already in place stay: yields the active request,
    or one that is never requested off the main thread). The previous handlers return after."""
    global _active
    if _active is not None:
        yield _active
        return
    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        yield StopSignals()
        return
    stop = StopSignals()
    previous = {s: signal.signal(s, stop.handle) for s in SIGNALS}
    _active = stop
    try:
        yield stop
    finally:
        _active = None
        for s, handler in previous.items():
            signal.signal(s, handler)


@contextlib.contextmanager
def keep_signal_handlers() -> Iterator[None]:
    """Put this process's SIGTERM and SIGINT handlers back after the block: for a library call that
    installs its own (`ray.init` sets a SIGTERM handler that exits with the signal's number)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            if handler is not None:  # None: set from C, not restorable from Python
                signal.signal(s, handler)


__all__ = [
    "SIGNALS",
    "StopSignals",
    "Stopped",
    "init_process",
    "keep_freed_memory",
    "keep_signal_handlers",
    "stop_on_signals",
]
