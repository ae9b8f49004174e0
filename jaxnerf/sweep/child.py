"""A run's child process (train or eval) with its output appended to the run's log.

Shared by the two backends: the local runner calls run_logged on the sweep's machine,
the Ray backend inside a task on the node Ray picked (jaxnerf/sweep/node.py).
"""

from __future__ import annotations

import datetime
import os
import pathlib
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence

from jaxnerf.runs.attempt_fence import STALE_EXIT_CODE

# Driver variables a run on another node gets too: they decide what XLA compiles and
# where its cache is, so runs on every node compute the same bits as the driver would.
FORWARDED_PREFIXES = ("JAX_", "XLA_", "JAXNERF_")

# A child's lines the sweep repeats as progress.
PROGRESS_PREFIXES = ("step ", "[eval")

# What a child starts as: pins itself to its cores, arms its parent-death signal where
# asked (a Ray task's children), then executes the command. Both callers of Popen run
# threads (a Ray worker, the driver's thread pool), where a preexec_fn is unsafe; this
# runs in the child's own interpreter. PR_SET_PDEATHSIG fires when the thread that
# started the child ends: the Ray task's thread waits for its child, so it fires when
# the worker dies.
_LAUNCHER = """
import ctypes, ctypes.util, os, signal, sys
cores, parent, command = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
if cores:
    os.sched_setaffinity(0, [int(core) for core in cores.split(",")])
if parent:
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.prctl(1, signal.SIGKILL) != 0 or os.getppid() != parent:
        sys.exit("the process that started this child is gone")
os.execv(command[0], command)
"""


def launcher(cores: Sequence[int] = (), die_with_parent: bool = False) -> list[str]:
    """The prefix that starts a command through the launcher: pinned to cores (none
    given: where it may run now), and killed (SIGKILL) when the process starting it
    dies, with die_with_parent."""
    parent = os.getpid() if die_with_parent else 0
    pinned = ",".join(map(str, cores))
    return [sys.executable, "-I", "-S", "-c", _LAUNCHER, pinned, str(parent)]


def child_env(sweep_dir: pathlib.Path, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of train/eval: unbuffered output, a shared compilation cache."""
    env = dict(os.environ if base is None else base)
    env["PYTHONUNBUFFERED"] = "1"  # Progress lines reach the log as they are printed.
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(sweep_dir / "jax_cache"))
    return env


def forwarded_env(env: Mapping[str, str]) -> dict[str, str]:
    """The part of a child environment that travels with a run to another node."""
    return {k: v for k, v in env.items() if k.startswith(FORWARDED_PREFIXES)}


def log_header(command: Sequence[str], where: str = "") -> str:
    """The line that opens each attempt in a log: '# <time> [on node X] $ <command>'."""
    stamp = datetime.datetime.now().isoformat(timespec="seconds")
    on = f" on {where}" if where else ""
    return f"# {stamp}{on} $ {shlex.join(command)}\n"


def header_where(line: str) -> str | None:
    """Where a log_header line says its attempt ran ('' where it names no place); None
    for any other line."""
    if not (line.startswith("# ") and " $ " in line):
        return None
    head = line.split(" $ ", 1)[0]
    return head.split(" on ", 1)[1] if " on " in head else ""


def run_logged(
    command: Sequence[str],
    log_path: pathlib.Path,
    *,
    env: Mapping[str, str],
    where: str = "",
    cwd: str | None = None,
    pass_fds: Sequence[int] = (),
    new_session: bool = True,
    launch: Sequence[str] = (),
    start: Callable[[Callable[[], subprocess.Popen]], subprocess.Popen | None] | None = None,
    on_start: Callable[[subprocess.Popen], None] | None = None,
    on_line: Callable[[str], None] | None = None,
    may_write: Callable[[], bool] | None = None,
) -> tuple[int, float]:
    """Runs command with its output appended to log_path; (exit code, seconds).

    launch: what the command is started through (launcher()'s prefix); the log names
    the command alone. start, when given, is handed the function that starts the
    process and calls it (under a lock of the caller's, say), or returns None to refuse
    the start because a stop request came first: run_logged then returns (130, 0.0).
    on_start sees the process once it runs, on_line every output line (the log gets them
    all). may_write is asked before each write to the log: once it says no (another
    attempt owns the run), the child is killed and nothing more is written; the exit
    code is then attempt_fence's STALE_EXIT_CODE.
    """
    began = time.monotonic()

    def popen() -> subprocess.Popen:
        return subprocess.Popen(
            [*launch, *command],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=dict(env),
            cwd=cwd,
            start_new_session=new_session,
            pass_fds=tuple(pass_fds),
        )

    proc = start(popen) if start else popen()
    if proc is None:
        return 130, 0.0
    # Opened once the child runs (its output waits in the pipe until read below), so
    # that a refused start leaves no attempt in the log.
    with open(log_path, "a") as log:
        fenced = may_write is not None and not may_write()
        if not fenced:
            log.write(log_header(command, where))
            log.flush()
        if on_start:
            on_start(proc)
        assert proc.stdout is not None
        try:
            if fenced:
                proc.send_signal(signal.SIGKILL)
            for line in proc.stdout if not fenced else ():
                fenced = fenced or (may_write is not None and not may_write())
                if fenced:
                    proc.send_signal(signal.SIGKILL)
                    break
                log.write(line)
                log.flush()
                if on_line and line.startswith(PROGRESS_PREFIXES):
                    on_line(line.rstrip())
        finally:
            returncode = proc.wait()
    if fenced:
        returncode = STALE_EXIT_CODE
    return returncode, time.monotonic() - began
