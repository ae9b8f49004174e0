"""Fencing of a run's stale attempts: a process writes into a run folder only while it
is the run's current attempt.

A sweep on a cluster starts a run again elsewhere when the run's node looks lost, yet a
node that was only cut off (a network partition, a stopped machine) may still hold a
trainer that wakes up later, in the same folder. So the sweep's driver records each
attempt's number in <run>/attempt.json (atomically) before the attempt starts, and
hands the attempt its number in $JAXNERF_RUN_ATTEMPT. Before every checkpoint and every
record it writes, the trainer reads the file back: a newer number means that another
attempt owns the folder, and the process exits at once (code 75) without writing, its
cleanup skipped too, since cleanup writes.

A write already under way when the process was cut off finishes when it wakes (each is
atomic: a temporary file renamed); every write it starts after that is refused. A
process started without $JAXNERF_RUN_ATTEMPT (by hand, by the local backend, whose
flock on the run is reliable on one machine) is its run's only writer and checks
nothing.

The state is the process's own, like its signal handlers: every writer of a run folder
asks check(), so the one fence is installed once by the app rather than handed to each.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys

ATTEMPT_FILE = "attempt.json"
ATTEMPT_VARIABLE = "JAXNERF_RUN_ATTEMPT"
STALE_EXIT_CODE = 75  # EX_TEMPFAIL: the run goes on, in another attempt.

_installed: tuple[pathlib.Path, int] | None = None


def read_attempt(run_dir: str | os.PathLike) -> int:
    """The run's current attempt number (0 where none was recorded)."""
    try:
        record = json.loads((pathlib.Path(run_dir) / ATTEMPT_FILE).read_text())
        return int(record["attempt"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def write_attempt(run_dir: str | os.PathLike, attempt: int, **details: object) -> None:
    """Records attempt as the run's current one (temporary file, then rename)."""
    path = pathlib.Path(run_dir) / ATTEMPT_FILE
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"attempt": attempt, **details}, sort_keys=True) + "\n")
    os.replace(tmp, path)


def install(run_dir: str | os.PathLike, environ: dict[str, str] | None = None) -> int | None:
    """Fences this process into the attempt $JAXNERF_RUN_ATTEMPT names (None where it
    names none: nothing is checked) and checks it once now."""
    global _installed
    value = (os.environ if environ is None else environ).get(ATTEMPT_VARIABLE, "")
    if not value:
        _installed = None
        return None
    _installed = (pathlib.Path(run_dir), int(value))
    check("start")
    return _installed[1]


def uninstall() -> None:
    global _installed
    _installed = None


def is_current(run_dir: str | os.PathLike, attempt: int) -> bool:
    """Whether attempt is still the run's current one (a missing record is not)."""
    return read_attempt(run_dir) == attempt


def check(what: str) -> None:
    """Returns where this process may write `what` into its run folder; where another
    attempt owns the folder, says so on stderr and exits with STALE_EXIT_CODE at once."""
    if _installed is None:
        return
    run_dir, attempt = _installed
    if is_current(run_dir, attempt):
        return
    current = read_attempt(run_dir)
    sys.stderr.write(
        f"jaxnerf: attempt {attempt} of {run_dir} is stale (the run's current attempt is "
        f"{current or 'unrecorded'}); exiting without writing {what}.\n"
    )
    sys.stderr.flush()
    os._exit(STALE_EXIT_CODE)
