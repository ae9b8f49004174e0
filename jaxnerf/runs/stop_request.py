"""A training run's stop request: SIGINT/SIGTERM save a checkpoint and exit with 130,
and a run stuck in native code or asked twice exits at once (nothing saved is lost)."""

from __future__ import annotations

import contextlib
import os
import pathlib
import signal
import sys
import threading
import time
from collections.abc import Callable

from jaxnerf.errors import StopSignal

# How long the stop watcher waits for the main thread to run the signal handler before
# it exits the process itself: Python code runs it within microseconds, but native code
# (an XLA compilation) can hold the main thread for a minute.
HANDLER_GRACE_S = 3.0


class StopWithNothingToSave(StopSignal):
    """Raised by the stop handler where the main thread is, when the run holds nothing
    beyond its newest checkpoint; train() turns it into the exit."""


class StopRequest:
    """SIGINT/SIGTERM: a checkpoint, then exit 130 with a line saying how to resume.

    The training loop honours a request between steps: it saves, and SystemExit(130)
    takes the run's cleanup (viewer, TensorBoard, checkpointer) on its way out. While
    the run holds nothing beyond its newest checkpoint (loading data, restoring,
    compiling, a fresh state), the handler raises StopWithNothingToSave where the main
    thread is instead, which takes the same way out at once.

    Two forced exits (os._exit) remain, where the way out cannot be taken; they skip
    the cleanup, and lose nothing saved (checkpoint writes are atomic). Python runs the
    handler only between bytecodes, so native code holding the main thread (an XLA
    compilation) delays it: a watcher thread, which learns of signals through
    signal.set_wakeup_fd, exits when the run holds nothing unsaved and the handler has
    not run within HANDLER_GRACE_S. And a second signal exits at once without saving,
    for a user who will not wait for a save or a cleanup that hangs.
    """

    _SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, train_dir: pathlib.Path):
        self.train_dir = train_dir
        self.signal_name: str | None = None
        self._lock = threading.Lock()
        self._step: int | None = None  # The step of the state in memory.
        self._saved_step: int | None = None  # The newest checkpoint's.
        self._busy = 0  # Inside a checkpoint write or move.
        # On the way out (saving and exiting, or cleaning up): a signal is left to it.
        self._leaving = False
        self._handled = False  # The handler ran in the main thread.
        self._old_handlers = {sig: signal.signal(sig, self._handle) for sig in self._SIGNALS}
        self._read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._write_fd, False)
        self._old_wakeup_fd = signal.set_wakeup_fd(self._write_fd)
        self._watcher = threading.Thread(target=self._watch, name="stop-request", daemon=True)
        self._watcher.start()

    def _handle(self, signum, frame):
        first = self.signal_name is None
        if first:
            self.signal_name = signal.Signals(signum).name
        self._handled = True
        # Read without the lock, which the interrupted main thread may hold; it alone
        # changes these fields, so they are as it left them.
        if first and not self._leaving and self._idle():
            raise StopWithNothingToSave(self.signal_name)

    def _watch(self) -> None:
        received = 0
        while True:
            try:
                data = os.read(self._read_fd, 64)
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum not in self._SIGNALS:
                    continue
                received += 1
                name = signal.Signals(signum).name
                if received > 1:
                    with self._lock:
                        self._print_exit(name, "stopped without saving")
                        os._exit(130)
                deadline = time.monotonic() + HANDLER_GRACE_S
                while not self._handled and time.monotonic() < deadline:
                    time.sleep(0.02)
                with self._lock:
                    if not self._handled and not self._leaving and self._idle():
                        self._print_exit(name, "nothing new to save")
                        os._exit(130)

    def _idle(self) -> bool:
        """Whether the run holds nothing a checkpoint lacks (a fresh state counts)."""
        return not self._busy and (self._step is None or self._step <= (self._saved_step or 0))

    def _print_exit(self, name: str, what: str) -> None:
        where = (
            f"the newest checkpoint is step {self._saved_step}"
            if self._saved_step is not None
            else "there is no checkpoint yet"
        )
        print(
            f"{name}: {what}; {where}. Resume with the same command "
            f"(--train_dir={self.train_dir}).",
            flush=True,
        )
        sys.stderr.flush()

    def exit(self, save: Callable[[], None] | None = None) -> None:
        """Honours the request: saves unless idle, exits with 130 (SystemExit).

        save: None where the run holds nothing unsaved (after the cleanup, or after
          StopWithNothingToSave).
        """
        with self._lock:
            self._leaving = True
            idle = save is None or self._idle()
        if idle:
            what = "nothing new to save"
        else:
            save()
            what = "saved a checkpoint"
        with self._lock:
            self._print_exit(self.signal_name, what)
        sys.exit(130)

    def leave(self) -> None:
        """The run is cleaning up: a first signal from now on waits for train() to end."""
        with self._lock:
            self._leaving = True

    def made(self, step: int) -> None:
        with self._lock:
            self._step = step

    def saved(self, step: int | None) -> None:
        with self._lock:
            self._saved_step = step

    @contextlib.contextmanager
    def busy(self):
        with self._lock:
            self._busy += 1
        try:
            yield
        finally:
            with self._lock:
                self._busy -= 1

    def close(self) -> None:
        signal.set_wakeup_fd(self._old_wakeup_fd)
        for sig, handler in self._old_handlers.items():
            signal.signal(sig, handler)
        os.close(self._write_fd)  # The watcher reads end-of-file and returns.
        self._watcher.join(timeout=5)
        os.close(self._read_fd)
