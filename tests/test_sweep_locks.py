"""jaxnerf/sweep/locks.py: the sweep's lease on its folder, and CPU slots."""

import json
import os
import socket
import subprocess
import sys

import pytest

from jaxnerf.errors import ConfigError
from jaxnerf.sweep.locks import LEASE_FILE, CpuSlots, SweepLease, cpu_slot_folder


def test_one_sweep_per_folder_and_the_lease_goes_with_the_sweep(tmp_path):
    with SweepLease(tmp_path, "ray"):
        holder = json.loads((tmp_path / LEASE_FILE).read_text())
        assert holder["pid"] == os.getpid() and holder["backend"] == "ray"
        with pytest.raises(ConfigError, match=f"pid {os.getpid()} on {socket.gethostname()}"):
            SweepLease(tmp_path, "local").__enter__()
    assert not (tmp_path / LEASE_FILE).exists()
    with SweepLease(tmp_path, "local"):  # Free again.
        pass


def test_a_dead_sweeps_lease_is_taken_over_only_on_its_own_host(tmp_path):
    # A sweep of this host that was killed with SIGKILL: its pid is gone.
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    lease = tmp_path / LEASE_FILE
    record = {"host": socket.gethostname(), "pid": int(dead.stdout), "process_start": "1"}
    lease.write_text(json.dumps(record))
    with SweepLease(tmp_path, "local"):
        assert json.loads(lease.read_text())["pid"] == os.getpid()
    # Another host's lease: whether its sweep lives cannot be known here.
    lease.write_text(json.dumps({**record, "host": "another-host", "started": "then"}))
    with pytest.raises(ConfigError, match=f"another-host.*delete {lease}"):
        SweepLease(tmp_path, "ray").__enter__()
    # A live process of this host that took the pid later is not the lease's sweep.
    lease.write_text(json.dumps({**record, "pid": os.getpid(), "process_start": "0"}))
    with SweepLease(tmp_path, "local"):
        pass


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two cores")
def test_cpu_slots_hand_out_free_cores_first(tmp_path):
    first = CpuSlots(1, tmp_path)
    second = CpuSlots(1, tmp_path)
    assert len(first.cores) == len(second.cores) == 1 and first.cores != second.cores
    first.close()
    third = CpuSlots(1, tmp_path)
    assert third.cores == first.cores  # Freed, so free again.
    # More asked than free: shared cores, still the number asked for.
    crowded = CpuSlots(len(os.sched_getaffinity(0)) - 1, tmp_path)
    assert len(crowded.cores) == len(os.sched_getaffinity(0)) - 1
    for slots in (second, third, crowded):
        slots.close()
    assert CpuSlots(1000, tmp_path).cores == sorted(os.sched_getaffinity(0))


def test_cpu_slots_are_each_users_own(tmp_path):
    """The slot files live in a folder of this user's own, made 0700
    (<root>/jaxnerf-<uid>/cpu-slots): another user's files can neither lock a run out
    nor be used; a folder another user owns, or others may write into, is refused by
    name."""
    folder = cpu_slot_folder(tmp_path)
    assert folder == tmp_path / f"jaxnerf-{os.getuid()}" / "cpu-slots"
    for made in (folder, folder.parent):
        assert made.stat().st_mode & 0o777 == 0o700 and made.stat().st_uid == os.getuid()
    assert cpu_slot_folder(tmp_path) == folder  # Found again as it is.
    folder.chmod(0o777)
    with pytest.raises(ConfigError, match=f"{folder} is not this user's"):
        cpu_slot_folder(tmp_path)
    if os.getuid() == 0:  # Only root can give a folder away.
        folder.chmod(0o700)
        os.chown(folder.parent, 65534, 65534)
        with pytest.raises(ConfigError, match="owner uid 65534"):
            cpu_slot_folder(tmp_path)
