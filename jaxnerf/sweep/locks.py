"""What keeps one sweep per folder and runs apart: the sweep's lease, run locks, CPU slots.

The rule (docs/sweeps.md, "On a cluster"):
- The sweep's lease, <sweep_dir>/sweep.lock, is what guarantees one sweep per folder on
  any storage. The driver creates it with O_CREAT | O_EXCL, which is atomic on local
  disks and on NFS (v3 and later) alike, writes its host, pid and start into it and
  removes it when it exits. A second sweep finds it and stops with one error, unless the
  lease is this host's and its process is gone (a `kill -9`-ed sweep), when it takes
  the lease over.
- Each run's flock on <run_dir>/.lock, held by whoever starts the run's process (the
  driver locally, the Ray task on its node) and inherited by the process, keeps a new
  sweep from training a folder an orphaned trainer still uses. flock is reliable on a
  local disk and across the processes of one node; on NFS it is only as good as the
  server's lock manager, and some mounts (nolock, many FUSE bucket mounts) grant it to
  everyone. There it is a second line behind the lease, not the guarantee.
- CPU slots: a run given N CPUs of a node takes N free cores by flock on node-local
  files and is pinned to them, so that runs sharing a node do not share cores while
  others idle. The files are each user's own (/tmp/jaxnerf-<uid>/cpu-slots, made 0700,
  the same for every process of the user whatever its environment): another user's
  cannot lock a run out (nor do two users' runs keep off each other's cores).
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import time

from jaxnerf.errors import ConfigError

try:
    import fcntl
except ImportError:  # Windows has no flock: keeping one sweep per folder is then up to you.
    fcntl = None

LEASE_FILE = "sweep.lock"
# Not $TMPDIR: every process of a user on a node must find the same slots.
SLOT_ROOT = pathlib.Path("/tmp")


class RunLock:
    """An exclusive flock on <run_dir>/.lock, held while the sweep works on the run.

    The children inherit the descriptor, so the lock lasts until the sweep and its
    trainer have both exited: a second sweep never trains a folder an orphan still uses.
    """

    def __init__(self, run_dir: pathlib.Path):
        self.fd = os.open(run_dir / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        self.acquired = True
        if fcntl is not None:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                self.acquired = False

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc_info: object) -> None:
        os.close(self.fd)


def _process_start(pid: int) -> str | None:
    """A process's start time in clock ticks since boot (None: no such process), which
    tells a live process from a later one that got its pid."""
    try:
        stat = pathlib.Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def _lease_holder_gone(holder: dict) -> bool:
    """Whether the lease's sweep has certainly exited: only knowable on its own host."""
    if holder.get("host") != socket.gethostname():
        return False
    pid = holder.get("pid")
    if not isinstance(pid, int):
        return False
    start = _process_start(pid)
    return start is None or start != holder.get("process_start")


class SweepLease:
    """The sweep's exclusive lease on its folder (the rule above); a context manager."""

    def __init__(self, sweep_dir: pathlib.Path, backend: str):
        self.path = sweep_dir / LEASE_FILE
        self.backend = backend
        self.held = False

    def _record(self) -> dict:
        return {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "process_start": _process_start(os.getpid()),
            "backend": self.backend,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }

    def _create(self) -> bool:
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(self._record()) + "\n")
        return True

    def __enter__(self) -> SweepLease:
        for _ in range(2):
            if self._create():
                self.held = True
                return self
            try:
                holder = json.loads(self.path.read_text())
            except (OSError, ValueError):
                holder = {}
            if isinstance(holder, dict) and _lease_holder_gone(holder):
                # A sweep of this host that died without removing it: take it over.
                self.path.unlink(missing_ok=True)
                continue
            who = (
                f"pid {holder.get('pid')} on {holder.get('host')} "
                f"({holder.get('backend')} backend), since {holder.get('started')}"
                if isinstance(holder, dict) and holder
                else "an unreadable lease"
            )
            raise ConfigError(
                f"Another sweep works in {self.path.parent}: {who}. Wait for it, or, if "
                f"it is gone (its machine lost), delete {self.path} and run again."
            )
        raise ConfigError(f"Could not take the lease {self.path}; run the sweep again.")

    def __exit__(self, *exc_info: object) -> None:
        if self.held:
            self.path.unlink(missing_ok=True)
            self.held = False


def cpu_slot_folder(root: pathlib.Path = SLOT_ROOT) -> pathlib.Path:
    """This user's folder of CPU-slot files, <root>/jaxnerf-<uid>/cpu-slots, made 0700
    where missing; one error where it exists but another user owns it or others may
    write into it."""
    own = root / f"jaxnerf-{os.getuid()}"
    folders = [own, own / "cpu-slots"]
    for folder in folders:
        try:
            folder.mkdir(mode=0o700, exist_ok=True)
            info = folder.lstat()
        except OSError as e:
            raise ConfigError(f"Cannot make the CPU-slot folder {folder} ({e}).") from None
        if info.st_uid != os.getuid() or info.st_mode & 0o022 or not folder.is_dir():
            raise ConfigError(
                f"The CPU-slot folder {folder} is not this user's own (owner uid "
                f"{info.st_uid}, mode {info.st_mode & 0o777:o}): remove it and run again."
            )
    return folders[-1]


class CpuSlots:
    """N cores of this node taken for one run: free ones first, by flock on files in
    cpu_slot_folder(), held until close() and by the child that inherits fds."""

    def __init__(self, count: int, directory: pathlib.Path | None = None):
        allowed = sorted(os.sched_getaffinity(0))
        self.fds: list[int] = []
        if count >= len(allowed) or fcntl is None:
            self.cores = allowed
            return
        directory = directory or cpu_slot_folder()
        taken: list[int] = []
        for core in allowed:
            if len(taken) == count:
                break
            fd = os.open(directory / f"cpu{core}.lock", os.O_RDWR | os.O_CREAT, 0o600)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                continue
            taken.append(core)
            self.fds.append(fd)
        # More runs than cores (a node that claims more CPUs than it has): share the
        # first cores rather than wait; the run still gets exactly N threads.
        for core in allowed:
            if len(taken) == count:
                break
            if core not in taken:
                taken.append(core)
        self.cores = sorted(taken)

    def close(self) -> None:
        for fd in self.fds:
            os.close(fd)
        self.fds = []
