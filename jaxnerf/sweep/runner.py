"""The runner: trains (or resumes) and evaluates a plan's runs as child processes.

Sweeper works through the runs and decides, for each, what to do (skip it, train or
resume it, evaluate it) and what to record; a backend starts the child processes. The
local backend (LocalBackend, here) runs them on this machine, --parallel at a time,
each under a flock on its folder that the children inherit; the Ray backend
(jaxnerf/sweep/ray_backend.py) runs each as a Ray task on the node Ray picks. Either
way Ctrl-C or SIGTERM becomes a checkpoint and a clean stop of the running trainers.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent import futures
from typing import Any, Protocol

from jaxnerf import devices
from jaxnerf.reports.run_folders import is_finite_number, newest_test_metrics
from jaxnerf.runs import attempt_fence
from jaxnerf.sweep.child import child_env, launcher, run_logged
from jaxnerf.sweep.locks import CpuSlots, RunLock
from jaxnerf.sweep.plan import Plan, Run
from jaxnerf.sweep.state import (
    STATUS_FILE,
    config_conflict,
    is_finished,
    read_eval,
    read_status,
    write_json,
    write_run_flags,
)


@dataclasses.dataclass
class ChildResult:
    """How one child process went: its exit code and seconds; busy when another process
    held the run's lock where the child was to start, started False when a stop request
    came first (no child ran either way); the node and machine it ran on. On a cluster
    seconds sum the child's attempts, attempt_seconds lists them (None: one attempt)."""

    returncode: int
    seconds: float
    busy: bool = False
    started: bool = True
    node: dict[str, Any] | None = None
    machine: dict[str, Any] | None = None
    attempt_seconds: list[float] | None = None


class Backend(Protocol):
    """Where a sweep's child processes run (LocalBackend, ray_backend.RayBackend)."""

    name: str

    def workers(self, plan: Plan) -> int:
        """How many runs the sweep works on at once."""

    def hold(self, run: Run) -> contextlib.AbstractContextManager[Any]:
        """The run's lock while the driver works on it; .acquired False when busy."""

    def call(
        self,
        run: Run,
        command: list[str],
        log_path: pathlib.Path,
        held: Any,
        on_line: Callable[[str], None],
    ) -> ChildResult:
        """Runs one child of the run with its output in log_path."""

    def interrupt(self, first: bool) -> int:
        """Asks the running children to checkpoint and stop; how many were asked."""


class LocalBackend:
    """Children on this machine, `parallel` runs at a time, each under its run's flock."""

    name = "local"

    def __init__(self, sweep_dir: pathlib.Path, parallel: int = 1, cpus_per_run: int = 0):
        self.parallel = parallel
        self.cpus_per_run = cpus_per_run  # 0: every core of the machine for each child.
        self.env = child_env(sweep_dir)
        self.stopping = False
        self._live: set[subprocess.Popen] = set()
        self._live_lock = threading.Lock()

    def workers(self, plan: Plan) -> int:
        return self.parallel

    def hold(self, run: Run) -> RunLock:
        return RunLock(run.run_dir)

    def call(
        self,
        run: Run,
        command: list[str],
        log_path: pathlib.Path,
        held: RunLock,
        on_line: Callable[[str], None],
    ) -> ChildResult:
        def start(popen: Callable[[], subprocess.Popen]) -> subprocess.Popen | None:
            # Checked under the lock the signal handler takes, so no child starts
            # unseen after a stop request.
            with self._live_lock:
                if self.stopping:
                    return None
                proc = popen()
                self._live.add(proc)
                return proc

        proc_box: list[subprocess.Popen] = []
        if (run.run_dir / attempt_fence.ATTEMPT_FILE).exists():
            # An earlier sweep ran this run on a cluster: its attempts, one of which a
            # cut-off node may still hold, are stale from now on.
            attempt_fence.new_attempt(run.run_dir, driver=f"local {os.getpid()}")
        slots = CpuSlots(self.cpus_per_run) if self.cpus_per_run else None
        try:
            returncode, seconds = run_logged(
                command,
                log_path,
                env=self.env,
                where=f"cores {','.join(map(str, slots.cores))}" if slots else "",
                pass_fds=(held.fd, *(slots.fds if slots else ())),
                launch=launcher(slots.cores) if slots else (),
                start=start,
                on_start=proc_box.append,
                on_line=on_line,
            )
        finally:
            if slots:
                slots.close()
            with self._live_lock:
                self._live.difference_update(proc_box)
        if not proc_box:  # A stop request came before the child could start.
            return ChildResult(returncode, seconds, started=False)
        # The times are this machine's: a sweep resumed elsewhere says so.
        return ChildResult(returncode, seconds, machine=devices.machine())

    def interrupt(self, first: bool) -> int:
        with self._live_lock:
            self.stopping = True
            live = list(self._live)
        # Children run in their own session, so only the sweep sees a terminal's Ctrl-C;
        # one SIGTERM each makes a trainer checkpoint and exit, a second one stops it now.
        for proc in live:
            try:
                proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
        return len(live)


def _elapsed(seconds: float) -> str:
    return str(datetime.timedelta(seconds=int(seconds)))


class Sweeper:
    """Works through a plan's runs on a backend and stops them on a signal."""

    def __init__(
        self,
        plan: Plan,
        parallel: int = 1,
        backend: Backend | None = None,
        cpus_per_run: int = 0,
    ):
        self.plan = plan
        self.backend = backend or LocalBackend(plan.sweep_dir, parallel, cpus_per_run)
        self.stop = threading.Event()
        self._print_lock = threading.Lock()
        self._start = time.monotonic()

    def say(self, index: int, run: Run, message: str) -> None:
        prefix = f"[{index}/{len(self.plan.runs)} {_elapsed(time.monotonic() - self._start)}]"
        with self._print_lock:
            print(f"{prefix} {run.description}: {message}", flush=True)

    def run_all(self) -> dict[str, str]:
        """Runs every unfinished run; returns run name -> outcome.

        Outcomes: 'skipped' (finished before), 'done', 'failed', 'busy' (another process
        holds the run), 'interrupted' (stopped by a signal; resumable), 'not started'
        (pending when a signal came).
        """
        handled = [signal.SIGINT, signal.SIGTERM] + (
            [signal.SIGHUP] if hasattr(signal, "SIGHUP") else []
        )
        previous = {sig: signal.signal(sig, self._interrupt) for sig in handled}
        try:
            workers = max(1, self.backend.workers(self.plan))
            with futures.ThreadPoolExecutor(max_workers=workers) as pool:
                jobs = {
                    pool.submit(self.run_one, i + 1, run): run
                    for i, run in enumerate(self.plan.runs)
                }
                return {jobs[job].name: job.result() for job in futures.as_completed(jobs)}
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def _interrupt(self, signum: int, frame: object) -> None:
        first = not self.stop.is_set()
        self.stop.set()
        asked = self.backend.interrupt(first)
        name = signal.Signals(signum).name
        if first:
            print(
                f"{name}: stopping {asked} running process(es) after a checkpoint and "
                "starting no more runs; re-run the same command to resume.",
                flush=True,
            )
        else:
            print(f"{name} again: asking the running processes to stop now.", flush=True)

    def run_one(self, index: int, run: Run) -> str:
        """Trains (or resumes) and evaluates one run unless it is finished; its outcome."""
        max_images = self.plan.eval_max_images
        conflict = config_conflict(run)
        if conflict:
            self.say(index, run, f"failed: {conflict}")
            return "failed"
        if is_finished(run, max_images):
            self.say(index, run, f"skipped, finished ({run.metrics_path.parent.name})")
            return "skipped"
        if self.stop.is_set():
            return "not started"
        run.run_dir.mkdir(parents=True, exist_ok=True)
        with self.backend.hold(run) as held:
            if not held.acquired:
                self.say(index, run, f"busy: another process is working in {run.run_dir}")
                return "busy"
            status = read_status(run)
            status.update(name=run.name, config_hash=run.config_hash)
            # Unrecorded until it is done: metrics.json may be replaced by then.
            status.pop("eval_max_images", None)
            work = self._evaluate_trained if status.get("trained") else self._train_and_evaluate
            failure = work(index, run, status, held)
            if failure:
                return failure
        metrics = read_eval(run)
        if metrics is None or not is_finished(run, max_images):
            self.say(index, run, f"failed: the evaluation wrote no {run.metrics_path}")
            return "failed"
        self.say(
            index,
            run,
            f"done: test PSNR {metrics['psnr']:.2f} dB, SSIM {metrics['ssim']:.4f} "
            f"(train {status.get('train_seconds', 0.0):.0f} s)",
        )
        return "done"

    def _which_images(self) -> str:
        max_images = self.plan.eval_max_images
        return f"the first {max_images}" if max_images else "all"

    def _train_and_evaluate(self, index: int, run: Run, status: dict, held: Any) -> str | None:
        """Trains (or resumes) the run and evaluates it at the end, recording both in
        status; None when done, else the outcome."""
        max_images = self.plan.eval_max_images
        flagfile = write_run_flags(run)
        checkpoints = run.run_dir / "checkpoints"
        resuming = checkpoints.is_dir() and any(checkpoints.iterdir())
        log = run.run_dir / "train.log"
        how = "resuming training from its checkpoint" if resuming else "training"
        which = self._which_images()
        self.say(index, run, f"{how}, then evaluating on {which} test images (log: {log})")
        # One process trains and evaluates (run.flags sets --eval_at_end), which
        # saves the evaluation a process start, a restore and its compiles. The
        # sweep compares the hashed fields itself (config_conflict); the others
        # may change between sweeps, as NOT_HASHED says.
        command = [
            sys.executable,
            "-m",
            "jaxnerf.train",
            f"--flagfile={flagfile}",
            "--allow_config_change",
        ]
        result = self._call(index, run, command, log, held)
        if result.busy or not result.started:
            return "busy" if result.busy else "not started"
        returncode = result.returncode
        eval_seconds = _evaluation_seconds(run.run_dir) if returncode == 0 else 0.0
        # Every attempt counts towards the run's train time, a stopped one too, and so
        # does each attempt on a cluster that a lost node ended.
        status["train_seconds"] = status.get("train_seconds", 0.0) + result.seconds - eval_seconds
        if result.attempt_seconds is not None:
            status["attempt_seconds"] = status.get("attempt_seconds", []) + result.attempt_seconds
        status["trained"] = returncode == 0
        self._record_where(status, result, run)
        if returncode == 0:
            status.update(eval_seconds=eval_seconds, eval_max_images=max_images)
        write_json(run.run_dir / STATUS_FILE, status)
        if returncode != 0:
            return self._failed(index, run, returncode, log)
        return None

    def _evaluate_trained(self, index: int, run: Run, status: dict, held: Any) -> str | None:
        """Evaluates a run an earlier sweep trained but whose evaluation did not finish,
        recording it in status; None when done, else the outcome."""
        max_images = self.plan.eval_max_images
        write_json(run.run_dir / STATUS_FILE, status)
        log = run.run_dir / "eval.log"
        self.say(index, run, f"evaluating on {self._which_images()} test images")
        command = [
            sys.executable,
            "-m",
            "jaxnerf.eval",
            f"--train_dir={run.run_dir}",
            f"--data_dir={run.config.data_dir}",
            f"--max_images={max_images}",
        ]
        result = self._call(index, run, command, log, held)
        if result.busy or not result.started:
            return "busy" if result.busy else "not started"
        if result.returncode != 0:
            if not self.stop.is_set():
                # Train again next time: on a complete run that is a quick no-op
                # before its evaluation, and it restores a checkpoint the
                # evaluation may have found missing.
                status["trained"] = False
                write_json(run.run_dir / STATUS_FILE, status)
            return self._failed(index, run, result.returncode, log)
        status.update(eval_seconds=_evaluation_seconds(run.run_dir), eval_max_images=max_images)
        self._record_where(status, result, run)
        write_json(run.run_dir / STATUS_FILE, status)
        return None

    @staticmethod
    def _record_where(status: dict, result: ChildResult, run: Run) -> None:
        """Records the machine (and the node, on a cluster) of the run's last attempt."""
        machine = result.machine
        if machine is None:
            # A run on a node: its evaluation's own record, made by the child itself.
            found = newest_test_metrics(run.run_dir)
            machine = found[1].get("machine") if found else None
        if machine is not None:
            status["machine"] = machine
        if result.node is not None:
            status["node"] = result.node

    def _failed(self, index: int, run: Run, returncode: int, log: pathlib.Path) -> str:
        if self.stop.is_set():
            self.say(index, run, "stopped; re-run the sweep to resume it")
            return "interrupted"
        lines = [line for line in log.read_text().splitlines() if line.strip()]
        last = lines[-1].strip() if lines else ""
        self.say(index, run, f"failed (exit {returncode}): {last} [see {log}]")
        return "failed"

    def _call(
        self, index: int, run: Run, command: list[str], log_path: pathlib.Path, held: Any
    ) -> ChildResult:
        """Runs a child on the backend with its output in log_path."""
        if self.stop.is_set():
            return ChildResult(130, 0.0, started=False)
        return self.backend.call(
            run, command, log_path, held, lambda line: self.say(index, run, line)
        )


def _evaluation_seconds(run_dir: pathlib.Path) -> float:
    """The run's newest test evaluation's own time (its metrics.json's seconds), 0 where
    there is none."""
    found = newest_test_metrics(run_dir)
    seconds = None if found is None else found[1].get("seconds")
    return float(seconds) if is_finite_number(seconds) else 0.0
