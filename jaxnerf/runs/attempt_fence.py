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

A write already under way when the process was cut off finishes when it wakes (a
checkpoint is written whole into a temporary folder that is renamed at the end); every
write it starts after that is refused. A process started without $JAXNERF_RUN_ATTEMPT
(by hand, by the local backend) checks nothing; the local backend records a new attempt
of its own where a run folder holds an attempt record, so that the attempts of an
earlier sweep on a cluster are stale once it works there.

The state is the process's own, like its signal handlers: every writer of a run folder
asks check(), so the one fence is installed once by the app rather than handed to each.
"""

from __future__ import annotations

import json
import os
import pathlib
import secrets
import sys
import time

ATTEMPT_FILE = "attempt.json"
ATTEMPT_VARIABLE = "JAXNERF_RUN_ATTEMPT"
STALE_EXIT_CODE = 75  # EX_TEMPFAIL: the run goes on, in another attempt.
# A record that cannot be read (a network filesystem's hiccup) is read again this many
# times, 0.1 s apart, before the attempt counts as stale.
_READS = 5

_installed: tuple[pathlib.Path, str] | None = None


def _record(run_dir: str | os.PathLike) -> dict | None:
    """The run's attempt record, read again on a failure; None where there is none."""
    path = pathlib.Path(run_dir) / ATTEMPT_FILE
    for read in range(_READS):
        try:
            record = json.loads(path.read_text())
            if isinstance(record, dict) and isinstance(record.get("attempt"), int):
                return record
        except (OSError, ValueError):
            pass
        if read + 1 < _READS:
            time.sleep(0.1)
    return None


def read_attempt(run_dir: str | os.PathLike) -> int:
    """The number of the run's current attempt (0 where none was recorded)."""
    record = _record(run_dir)
    return 0 if record is None else record["attempt"]


def current_id(run_dir: str | os.PathLike) -> str | None:
    """The id of the run's current attempt, 'number:token' (None where none is recorded)."""
    record = _record(run_dir)
    return None if record is None else f"{record['attempt']}:{record.get('token', '')}"


def new_attempt(run_dir: str | os.PathLike, **details: object) -> str:
    """Records a new attempt as the run's current one (a temporary file, then a rename)
    and returns its id for $JAXNERF_RUN_ATTEMPT. The token makes every id new, even
    where an unreadable record would repeat a number."""
    number, token = read_attempt(run_dir) + 1, secrets.token_hex(8)
    path = pathlib.Path(run_dir) / ATTEMPT_FILE
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    record = {"attempt": number, "token": token, **details}
    tmp.write_text(json.dumps(record, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return f"{number}:{token}"


def install(run_dir: str | os.PathLike, environ: dict[str, str] | None = None) -> str | None:
    """Fences this process into the attempt $JAXNERF_RUN_ATTEMPT names (None where it
    names none: nothing is checked) and checks it once now."""
    global _installed
    value = (os.environ if environ is None else environ).get(ATTEMPT_VARIABLE, "")
    if not value:
        _installed = None
        return None
    _installed = (pathlib.Path(run_dir), value)
    check("start")
    return value


def uninstall() -> None:
    global _installed
    _installed = None


def is_current(run_dir: str | os.PathLike, attempt_id: str) -> bool:
    """Whether attempt_id is still the run's current attempt (a missing record is not)."""
    return current_id(run_dir) == attempt_id


def check(what: str) -> None:
    """Returns where this process may write `what` into its run folder; where another
    attempt owns the folder, says so on stderr and exits with STALE_EXIT_CODE at once."""
    if _installed is None:
        return
    run_dir, attempt_id = _installed
    current = current_id(run_dir)
    if current == attempt_id:
        return
    sys.stderr.write(
        f"jaxnerf: attempt {attempt_id.split(':')[0]} of {run_dir} is stale (the run's "
        f"current attempt is {current.split(':')[0] if current else 'unrecorded'}); "
        f"exiting without writing {what}.\n"
    )
    sys.stderr.flush()
    os._exit(STALE_EXIT_CODE)
