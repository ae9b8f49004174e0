"""jaxnerf.sweep --backend=ray on a real two-node Ray cluster that the tests start.

The cluster: a head and a second node (`ray start --block`, each its own session, each
with one CPU and one `sweep_slot`, so that two runs at a time land one on each node;
the second in a mount namespace that hides one folder, where a sweep must refuse),
inside a network namespace that holds only loopback, so that nothing they open is
reachable from another machine (Ray binds every interface whatever
--node-ip-address says). Every process a test starts is stopped by its session id.

Bits are compared at one CPU a run: the runs of both backends are pinned to one core
each (--ray_cpus_per_run=1, --cpus_per_run=1).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import pytest

from experiments.local_cluster import LocalCluster, NoPrivateNetwork, kill_session, session_pids
from jaxnerf.hosts import private_network as network
from jaxnerf.runs.attempt_fence import STALE_EXIT_CODE, read_attempt
from jaxnerf.scenes import builtin as scene
from jaxnerf.sweep.locks import SLOT_ROOT
from jaxnerf.sweep.plan import prepare
from jaxnerf.sweep.report import TIMING_COLUMNS
from tests.test_sweep import TINY_BASE

pytestmark = pytest.mark.slow
ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]

# test_sweep.py's tiny network at a batch that makes a step some tens of milliseconds on
# one core, so that a run trains for seconds after its first checkpoint: time to stop or
# kill it.
_LONGER = {"batch_size": 1024, "max_steps": 60, "checkpoint_every": 15, "print_every": 15}
BASE = "".join(
    f"--{name}={_LONGER[name]}\n" if name in _LONGER else line + "\n"
    for line in TINY_BASE.splitlines()
    for name in [line.removeprefix("--").split("=")[0]]
)
GRID = ["num_freqs_xyz=0,2"]
SEEDS = "0,1"


def _cluster() -> LocalCluster:
    # The one reason to skip: no loopback-only namespace can be made here (never in CI).
    # Any other failure to start fails the tests.
    try:
        return LocalCluster(cpus_per_node=1)
    except NoPrivateNetwork as e:
        if os.environ.get("CI"):
            pytest.fail(f"The Ray cluster tests {e}.")
        pytest.skip(str(e))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, pathlib.Path]:
    root = tmp_path_factory.mktemp("ray_sweep")
    data_dir = scene.write_builtin_scene(
        root / "scene", image_size=16, num_train=2, num_val=1, num_test=1
    )
    base = root / "tiny.flags"
    base.write_text(BASE)
    return {"root": root, "base": base, "data_dir": data_dir, "cache": root / "jax_cache"}


def _hiding(folder: pathlib.Path) -> list[str]:
    """A command prefix: the command in a mount namespace of its own where folder is an
    empty tmpfs, as on a node that lacks the shared filesystem mounted there."""
    folder.mkdir(parents=True, exist_ok=True)
    return ["unshare", "--mount", "--propagation", "private", "--", "sh", "-c",
            f'mount -t tmpfs tmpfs "{folder}" && exec "$0" "$@"']  # fmt: skip


@pytest.fixture(scope="module")
def cluster_and_local_sweep(inputs):
    """(the cluster, the local backend's sweep folder): the local sweep of the same runs,
    one CPU a run as on the cluster, trains while the cluster starts."""
    local_dir = inputs["root"] / "local"
    local = subprocess.Popen(
        [sys.executable, "-m", "jaxnerf.sweep", *_args(inputs, local_dir), "--parallel=2",
         "--cpus_per_run=1"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO_ROOT,
        env=_env(inputs), start_new_session=True,
    )  # fmt: skip
    cluster = None
    try:
        cluster = _cluster()
        # The second node sees every folder the head sees but <root>/unshared.
        cluster.add_node("second", prefix=_hiding(inputs["root"] / "unshared"))
        output = _finish(local, timeout=300)
        assert local.returncode == 0, output
        yield cluster, local_dir
    finally:
        if local.poll() is None:
            os.killpg(local.pid, signal.SIGKILL)
            local.wait()
        if cluster is not None:
            cluster.close()


@pytest.fixture(scope="module")
def cluster(cluster_and_local_sweep) -> LocalCluster:
    return cluster_and_local_sweep[0]


@pytest.fixture(scope="module")
def local_sweep(cluster_and_local_sweep) -> pathlib.Path:
    return cluster_and_local_sweep[1]


def _args(inputs, sweep_dir: pathlib.Path, seeds: str = SEEDS, grid=GRID) -> list[str]:
    return [f"--base={inputs['base']}", *[f"--grid={g}" for g in grid], f"--seeds={seeds}",
            f"--data_dir={inputs['data_dir']}", f"--sweep_dir={sweep_dir}",
            "--eval_max_images=1"]  # fmt: skip


def _env(inputs, cluster: LocalCluster | None = None) -> dict[str, str]:
    env = dict(cluster.env if cluster else os.environ, JAX_PLATFORMS="cpu")
    env.update(
        JAX_COMPILATION_CACHE_DIR=str(inputs["cache"]),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )
    return env


def _ray_sweep(
    inputs, cluster: LocalCluster, sweep_dir: pathlib.Path, seeds: str = SEEDS
) -> subprocess.Popen:
    command = [*cluster.ns, sys.executable, "-m", "jaxnerf.sweep",
               *_args(inputs, sweep_dir, seeds),
               "--backend=ray", f"--ray_address={cluster.address}", "--ray_cpus_per_run=1",
               "--ray_resources=sweep_slot=1", "--ray_max_retries=3"]  # fmt: skip
    return subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO_ROOT,
        env=_env(inputs, cluster), start_new_session=True,
    )  # fmt: skip


def _training(run_dir: pathlib.Path) -> bool:
    """Whether a run has saved a checkpoint and not yet its last step's."""
    saved = [p.name for p in run_dir.glob("checkpoints/*") if p.name.isdigit()]
    return bool(saved) and "60" not in saved


@contextlib.contextmanager
def _killed_at_the_end(proc: subprocess.Popen):
    """The sweep's process group, killed (and reaped) when the block ends with it still
    running (an assertion or a timeout inside): no test leaves a driver behind."""
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _finish(proc: subprocess.Popen, timeout: float = 240) -> str:
    with _killed_at_the_end(proc):
        output, _ = proc.communicate(timeout=timeout)
    return output


def _metrics_only(
    sweep_dir: pathlib.Path, names: tuple[str, ...] = ("results.csv", "results_summary.csv")
) -> dict[str, list[dict[str, str]]]:
    """The result tables without their timing columns, which differ between equal runs."""
    tables = {}
    for name in names:
        with open(sweep_dir / name, newline="") as f:
            rows = list(csv.DictReader(f))
        tables[name] = [
            {k: v for k, v in r.items() if not k.startswith(TIMING_COLUMNS)} for r in rows
        ]
    return tables


def _runs(inputs, sweep_dir: pathlib.Path, seeds: str = SEEDS):
    return prepare(
        sweep_dir, base=str(inputs["base"]), grid=GRID, seeds=seeds,
        data_dir=str(inputs["data_dir"]), eval_max_images=1,
    ).runs  # fmt: skip


def test_the_test_clusters_nodes_answer_on_loopback_alone(cluster):
    """Every listening socket of the head's and the second node's processes, read from
    /proc, answers on loopback alone (their namespace holds nothing else)."""
    pids = [pid for proc in cluster.nodes.values() for pid in session_pids(proc.pid)]
    listeners = network.listeners(pids)
    assert {"gcs_server", "raylet"} <= {listener.process for listener in listeners}
    assert not [str(listener) for listener in listeners if listener.exposed()]
    assert all(network.loopback_only(pid) for pid in pids)


def test_a_ray_sweep_stopped_and_resumed_over_two_nodes_equals_the_local_one(
    inputs, cluster, local_sweep
):
    """SIGTERM to the driver while its runs train on both nodes: the trainers checkpoint,
    the sweep exits 130 and says how to resume; the same command again resumes them (on
    whichever node) and gives the local backend's results, bit for bit."""
    sweep_dir = inputs["root"] / "ray"
    proc = _ray_sweep(inputs, cluster, sweep_dir)
    deadline = time.monotonic() + 180
    with _killed_at_the_end(proc):
        # A run trains past its first checkpoint.
        while not any(_training(run_dir) for run_dir in sweep_dir.glob("*__*")):
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "the runs never checkpointed"
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        stopped_output = _finish(proc, timeout=120)
    assert proc.returncode == 130, stopped_output
    assert "re-run the same command to resume" in stopped_output, stopped_output
    stopped = []
    for run in _runs(inputs, sweep_dir):
        log = run.run_dir / "train.log"
        if not log.exists():
            continue  # Never started: the stop came first.
        saved = [int(p.name) for p in run.run_dir.glob("checkpoints/*") if p.name.isdigit()]
        if not json.loads((run.run_dir / "sweep_run.json").read_text())["trained"]:
            # The trainer's SIGTERM handler saved the step it had reached (or had it
            # saved already) before it exited; one still starting had nothing to save.
            said = re.search(
                r"SIGTERM: (saved a checkpoint|nothing new to save); the newest checkpoint "
                r"is step (\d+)",
                log.read_text(),
            )
            if said:
                assert int(said.group(2)) == max(saved) >= 1, log.read_text()
                stopped.append(run)
            else:
                assert "there is no checkpoint yet" in log.read_text() and not saved
    assert stopped, stopped_output
    assert stopped_output.count("stopped; re-run the sweep to resume it") >= len(stopped)
    assert not (sweep_dir / "sweep.lock").exists()

    again = _ray_sweep(inputs, cluster, sweep_dir)
    output = _finish(again)
    assert again.returncode == 0, output
    assert re.search(r"Ray [0-9.]+: 2 node\(s\) of 127\.0\.0\.1:\d+, token authentication", output)
    assert _metrics_only(sweep_dir) == _metrics_only(local_sweep)
    for run in stopped:
        resumed = (run.run_dir / "train.log").read_text().split(" $ ")[-1]
        assert "Resumed from" in resumed, resumed
    for run in _runs(inputs, sweep_dir):
        status = json.loads((run.run_dir / "sweep_run.json").read_text())
        assert status["node"]["name"] in ("head", "second")
        # The run's own record of its machine: one core, as it was given.
        assert status["machine"]["cpu_cores"] == 1 and status["machine"]["cpu_model"]
    # Runs landed on both nodes.
    both = stopped_output + output
    assert "running on node head (" in both and "running on node second (" in both, both
    # The driver's lease is gone, and the probes' files with it.
    assert not (sweep_dir / "sweep.lock").exists()
    assert not list((sweep_dir / ".probe").iterdir())


def test_a_node_that_sees_another_sweep_folder_stops_the_sweep(inputs, cluster):
    """The second node's mount namespace hides <root>/unshared behind an empty tmpfs (as
    on a node without the shared filesystem): one error naming it, nothing trained."""
    sweep_dir = inputs["root"] / "unshared" / "sweep"
    proc = _ray_sweep(inputs, cluster, sweep_dir)
    output = _finish(proc)
    assert proc.returncode == 2, output  # jaxnerf's exit code for a refused input.
    errors = [line for line in output.splitlines() if "shared filesystem" in line]
    assert len(errors) == 1 and "node second (" in errors[0] and "node head" not in errors[0]
    assert "Nothing was trained" in errors[0] and "Traceback" not in output, output
    assert not list(sweep_dir.glob("*/train.log")) and not list(sweep_dir.glob("*/checkpoints"))
    assert not (sweep_dir / "sweep.lock").exists()


def _training_on(proc: subprocess.Popen, sweep_dir: pathlib.Path, node: str) -> pathlib.Path:
    """The folder of a run that trains past a checkpoint on the named node (waits)."""
    deadline = time.monotonic() + 180
    while True:
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() < deadline, f"no run trained on node {node}"
        for log in sweep_dir.glob("*/train.log"):
            if f"on node {node} (" in log.read_text() and _training(log.parent):
                return log.parent
        time.sleep(0.02)


def _attempt_headers(run_dir: pathlib.Path) -> list[str]:
    log = (run_dir / "train.log").read_text()
    return [line for line in log.splitlines() if line.startswith("# ") and " $ " in line]


def _check_retried(run_dir, output, local_sweep, sweep_dir, first: str, reason: str) -> None:
    """The run's two attempts (on `first`, then on any node, resumed from a checkpoint,
    for `reason`), both timed, and the seed-0 results of the local backend, bit for bit."""
    (rows,) = _metrics_only(sweep_dir, ("results.csv",)).values()
    (local_rows,) = _metrics_only(local_sweep, ("results.csv",)).values()
    assert rows == [row for row in local_rows if row["seed"] == "0"], output
    headers = _attempt_headers(run_dir)
    log = (run_dir / "train.log").read_text()
    assert len(headers) == 2 and f"on node {first} (" in headers[0], log
    # The second attempt resumed from a checkpoint: no run trained twice from step 0.
    assert "Resumed from" in log.split(headers[1])[1], log
    assert re.search(rf"restarted on node \w+ \(.*\(attempt 2: {re.escape(reason)}\)", output)
    status = json.loads((run_dir / "sweep_run.json").read_text())
    # Every attempt counts towards the train time, the lost one too.
    lost, last = status["attempt_seconds"]
    assert lost > 0 and last > 0, status
    assert status["train_seconds"] == pytest.approx(lost + last - status["eval_seconds"])
    assert json.loads((run_dir / "attempt.json").read_text())["attempt"] == 2


def test_a_lost_node_loses_nothing(inputs, cluster, local_sweep):
    """SIGKILL to every process of the second node while it trains a run: the driver
    starts the run again on the head, the trainer resumes from the run's checkpoint, and
    the results are the uninterrupted sweep's, bit for bit."""
    sweep_dir = inputs["root"] / "ray_lost"
    proc = _ray_sweep(inputs, cluster, sweep_dir, seeds="0")  # A run on each node.
    with _killed_at_the_end(proc):
        victim = _training_on(proc, sweep_dir, "second")
        cluster.lose("second")
        output = _finish(proc, timeout=300)
    assert proc.returncode == 0, output
    _check_retried(victim, output, local_sweep, sweep_dir, "second", "its node was lost")
    assert "on node head" in _attempt_headers(victim)[1]
    status = json.loads((victim / "sweep_run.json").read_text())
    assert status["node"]["name"] == "head"


def _process_state(pid: int) -> tuple[str, int]:
    """(state letter, exit status as waitpid reports it) of a process, from /proc."""
    fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return fields[0], int(fields[49])


def test_a_partitioned_node_writes_nothing_after_its_run_is_retried(inputs, cluster, local_sweep):
    """SIGSTOP to every process of a node while it trains a run (a node cut off, not
    dead): Ray declares it dead and the driver starts the run again elsewhere as attempt
    2. The stale trainer, continued alone while its node stays stopped, exits at its
    next write without writing (code 75); the rest of the node, continued, writes
    nothing either; the results are the local backend's, bit for bit."""
    cluster.add_node("cut")  # The test before lost the second node.
    sweep_dir = inputs["root"] / "ray_partition"
    proc = _ray_sweep(inputs, cluster, sweep_dir, seeds="0")
    node_pids = []
    try:
        victim = _training_on(proc, sweep_dir, "cut")
        node_pids = session_pids(cluster.nodes["cut"].pid)
        for pid in node_pids:
            os.kill(pid, signal.SIGSTOP)
        deadline = time.monotonic() + 120
        while read_attempt(victim) < 2:
            assert time.monotonic() < deadline, "the driver never started attempt 2"
            time.sleep(0.05)
        (trainer,) = [
            pid for pid in node_pids
            if b"jaxnerf.train" in pathlib.Path(f"/proc/{pid}/cmdline").read_bytes()
        ]  # fmt: skip
        os.kill(trainer, signal.SIGCONT)
        while _process_state(trainer)[0] != "Z":  # Its parent, stopped, cannot reap it.
            assert time.monotonic() < deadline, "the stale trainer never reached a write"
            time.sleep(0.05)
        assert os.waitstatus_to_exitcode(_process_state(trainer)[1]) == STALE_EXIT_CODE
    finally:
        for pid in node_pids:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
    with _killed_at_the_end(proc):
        output = _finish(proc, timeout=300)
    assert proc.returncode == 0, output
    _check_retried(victim, output, local_sweep, sweep_dir, "cut", "its node was lost")
    # Nothing of the stale attempt reached the log after the retry's header: neither
    # the trainer's last words nor the lines its stopped worker still held.
    log = (victim / "train.log").read_text()
    retry = log.split(_attempt_headers(victim)[1])[1]
    assert "is stale" not in log and "Resumed from" in retry, log
    steps = [int(m) for m in re.findall(r"^step (\d+)/", retry, flags=re.M)]
    assert steps == sorted(set(steps)), retry  # Each step once, in order: one writer.


def test_a_crashed_worker_is_retried_and_named(inputs, cluster, local_sweep):
    """SIGKILL to the Ray worker of a run on the head (its node lives on): its trainer
    dies with it (the launcher's parent-death signal), and the driver starts the run
    again, saying the worker died, not the node."""
    sweep_dir = inputs["root"] / "ray_worker"
    proc = _ray_sweep(inputs, cluster, sweep_dir, seeds="0")
    with _killed_at_the_end(proc):
        victim = _training_on(proc, sweep_dir, "head")
        (trainer,) = [
            pid for pid in session_pids(cluster.nodes["head"].pid)
            if b"jaxnerf.train" in pathlib.Path(f"/proc/{pid}/cmdline").read_bytes()
            and f"--flagfile={victim}".encode() in pathlib.Path(f"/proc/{pid}/cmdline").read_bytes()
        ]  # fmt: skip
        worker = int(pathlib.Path(f"/proc/{trainer}/stat").read_text().rsplit(")", 1)[1].split()[1])
        os.kill(worker, signal.SIGKILL)
        deadline = time.monotonic() + 30
        while pathlib.Path(f"/proc/{trainer}").exists() and _process_state(trainer)[0] != "Z":
            assert time.monotonic() < deadline, "the trainer outlived its worker"
            time.sleep(0.05)
        output = _finish(proc, timeout=300)
    assert proc.returncode == 0, output
    reason = "its Ray worker process died (its node lives)"
    _check_retried(victim, output, local_sweep, sweep_dir, "head", reason)


@dataclasses.dataclass
class _Watched:
    """A command run to its end while its processes' sockets were read every 0.2 s."""

    returncode: int
    output: str
    listeners: list[network.Listener]  # Every listening socket seen, once each.
    namespaces: set[str]  # The network namespaces of the processes that listened.
    uids: set[int]  # The real uids of its processes.
    left: list[int]  # Its processes still alive 10 s after it exited.


def _run_watching_sockets(command: list[str], env: dict[str, str]) -> _Watched:
    proc = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO_ROOT,
        env=env, start_new_session=True,
    )  # fmt: skip
    seen: dict[tuple, network.Listener] = {}
    namespaces: set[str] = set()
    uids: set[int] = set()
    stop = threading.Event()

    def watch() -> None:
        while not stop.wait(0.2):
            pids = sorted(set(session_pids(proc.pid)) | set(network.descendants(proc.pid)))
            for listener in network.listeners(pids):
                seen[(listener.pid, listener.bound, listener.port)] = listener
                try:
                    namespaces.add(os.readlink(f"/proc/{listener.pid}/ns/net"))
                except OSError:
                    pass
            for pid in pids:
                try:
                    uids.add(os.stat(f"/proc/{pid}").st_uid)
                except OSError:
                    pass

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        output = _finish(proc)
        deadline = time.monotonic() + 10
        while session_pids(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = session_pids(proc.pid)
    finally:
        stop.set()
        watcher.join()
        kill_session(proc.pid)  # Whatever of the cluster the driver started is left.
    return _Watched(proc.returncode, output, list(seen.values()), namespaces, uids, left)


def _check_private(watched: _Watched) -> None:
    """The sweep's own cluster came up, in a network namespace of its own, answered on
    loopback alone (read from its processes' sockets), and was stopped."""
    assert watched.returncode == 0, watched.output
    assert (
        "1 node(s) of a private cluster on this machine, listening on loopback only"
        in watched.output
    ), watched.output
    names = {listener.process for listener in watched.listeners}
    assert {"gcs_server", "raylet"} <= names, watched.listeners
    exposed = [str(listener) for listener in watched.listeners if listener.exposed()]
    assert not exposed, exposed
    assert watched.namespaces and os.readlink("/proc/self/ns/net") not in watched.namespaces
    assert not watched.left, watched.left  # The driver stopped the cluster it started.


def _stale_cluster_file(folder: pathlib.Path, address: str) -> pathlib.Path:
    """$RAY_TMPDIR/ray/ray_current_cluster naming address, as `ray start` leaves it."""
    (folder / "ray").mkdir(parents=True)
    current = folder / "ray" / "ray_current_cluster"
    current.write_text(address)
    return current


def test_a_private_cluster_neither_waits_for_nor_joins_a_stale_one(inputs, local_sweep, tmp_path):
    """--ray_address=local with a stale ray_current_cluster file on the machine (left by
    an earlier `ray start`): the sweep reads none of it, starts its own cluster in a
    loopback-only network namespace, with a token of its own outside ~/.ray, probes it
    and stops it, without waiting. (Its run, one the baseline finished, is skipped.)"""
    one = ["num_freqs_xyz=0"]
    sweep_dir = inputs["root"] / "ray_private"
    (finished,) = [p for p in local_sweep.glob("num_freqs_xyz=0,seed=0__*")]
    shutil.copytree(finished, sweep_dir / finished.name)
    home = tmp_path / "home"
    home.mkdir()
    current = _stale_cluster_file(tmp_path / "tmp", "127.0.0.1:9")
    env = dict(_env(inputs), HOME=str(home), RAY_TMPDIR=str(tmp_path / "tmp"))
    env.pop("RAY_AUTH_TOKEN_PATH", None)
    command = [sys.executable, "-m", "jaxnerf.sweep",
               *_args(inputs, sweep_dir, "0", grid=one), "--backend=ray",
               "--ray_address=local", "--ray_cpus_per_run=1"]  # fmt: skip
    began = time.monotonic()
    watched = _run_watching_sockets(command, env)
    _check_private(watched)
    assert time.monotonic() - began < 60 and "Failed to connect" not in watched.output
    assert "skipped, finished" in watched.output and not list((sweep_dir / ".probe").iterdir())
    assert not (home / ".ray").exists()
    assert current.read_text() == "127.0.0.1:9" and os.listdir(current.parent) == [current.name]


NOBODY = 65534


def _as_nobody(stash: pathlib.Path) -> list[str]:
    """A command prefix: the command as user nobody, in a mount namespace of its own in
    which each folder on the way to this interpreter or this checkout that only its
    owner may enter (pyenv's /root, say) is a tmpfs holding just those two."""
    blocked: dict[pathlib.Path, list[pathlib.Path]] = {}
    for path in (pathlib.Path(sys.base_prefix).resolve(), REPO_ROOT):
        for folder in [*reversed(path.parents), path][1:]:
            if not folder.stat().st_mode & 0o001:
                blocked.setdefault(folder, []).append(path)
                break
    steps = []
    for i, (folder, paths) in enumerate(blocked.items()):
        for j, path in enumerate(paths):
            (stash / f"{i}-{j}").mkdir(parents=True)
            steps.append(f'mount --bind "{path}" "{stash}/{i}-{j}"')
        steps.append(f'mount -t tmpfs -o mode=755 tmpfs "{folder}"')
        steps += [
            f'mkdir -p "{p}" && mount --bind "{stash}/{i}-{j}" "{p}"' for j, p in enumerate(paths)
        ]
    steps.append(f'exec setpriv --reuid={NOBODY} --regid={NOBODY} --clear-groups -- "$0" "$@"')
    return ["unshare", "--mount", "--propagation", "private", "--", "sh", "-c", " && ".join(steps)]


@pytest.fixture
def nobodys_folder():
    """A folder user nobody may write into (pytest's own are root's alone)."""
    folder = pathlib.Path(tempfile.mkdtemp(prefix="jaxnerf-nobody-", dir="/tmp"))
    folder.chmod(0o755)
    slots = SLOT_ROOT / f"jaxnerf-{NOBODY}"
    had_slots = slots.exists()
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)
        if not had_slots:
            shutil.rmtree(slots, ignore_errors=True)


def test_a_private_cluster_of_a_user_who_is_not_root(inputs, cluster, local_sweep, nobodys_folder):
    """--ray_address=local as user nobody, with a ray_current_cluster file naming a
    live cluster of another user's (root's, the module's): the sweep makes its own
    namespace as an unprivileged user (a user namespace around a network namespace),
    trains its run there on one core of its own CPU slots, answers on loopback alone,
    never joins the other cluster, and gives the local backend's result bit for bit."""
    data_dir = scene.write_builtin_scene(
        nobodys_folder / "scene", image_size=16, num_train=2, num_val=1, num_test=1
    )
    mine = {name: nobodys_folder / name for name in ("home", "sweep", "cache", "tmp")}
    current = _stale_cluster_file(mine["tmp"], cluster.address)
    for folder in mine.values():
        folder.mkdir(exist_ok=True)
        os.chown(folder, NOBODY, NOBODY)
    base = nobodys_folder / "tiny.flags"
    shutil.copy(inputs["base"], base)
    env = dict(os.environ, JAX_PLATFORMS="cpu", HOME=str(mine["home"]), RAY_TMPDIR=str(mine["tmp"]),
               JAX_COMPILATION_CACHE_DIR=str(mine["cache"]),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")  # fmt: skip
    for name in ("RAY_AUTH_TOKEN_PATH", "XDG_RUNTIME_DIR", "RAY_ADDRESS"):
        env.pop(name, None)
    command = [*_as_nobody(nobodys_folder / "stash"), sys.executable, "-m", "jaxnerf.sweep",
               f"--base={base}", "--grid=num_freqs_xyz=0", "--seeds=0", f"--data_dir={data_dir}",
               f"--sweep_dir={mine['sweep']}", "--eval_max_images=1", "--backend=ray",
               "--ray_address=local", "--ray_cpus_per_run=1"]  # fmt: skip
    watched = _run_watching_sockets(command, env)
    _check_private(watched)
    assert watched.uids == {NOBODY}, watched.uids
    holder_namespace = os.readlink(f"/proc/{cluster.holder.pid}/ns/net")
    assert holder_namespace not in watched.namespaces  # Not the live cluster's network.
    assert current.read_text() == cluster.address
    (run_dir,) = mine["sweep"].glob("num_freqs_xyz=0,seed=0__*")
    status = json.loads((run_dir / "sweep_run.json").read_text())
    assert status["node"]["name"] not in ("head", "second", "cut"), status
    assert status["machine"]["cpu_cores"] == 1
    (rows,) = _metrics_only(mine["sweep"], ("results.csv",)).values()
    (local_rows,) = _metrics_only(local_sweep, ("results.csv",)).values()
    assert rows == [r for r in local_rows if r["seed"] == "0" and r["num_freqs_xyz"] == "0"]
    assert not (mine["home"] / ".ray").exists()
    slots = SLOT_ROOT / f"jaxnerf-{NOBODY}" / "cpu-slots"
    assert slots.stat().st_uid == NOBODY and slots.stat().st_mode & 0o777 == 0o700


def test_a_private_cluster_that_no_namespace_can_hold_is_refused(inputs, tmp_path):
    """Where no loopback-only namespace can be made (no CAP_SYS_ADMIN, user namespaces
    at their limit), --ray_address=local starts nothing and stops with one error that
    says why and what to do instead."""
    assert not network.loopback_only(), "this test needs a network with more than loopback"
    no_namespaces = ["unshare", "--user", "--map-root-user", "--", "sh", "-c",
                     "echo 0 > /proc/sys/user/max_user_namespaces && exec setpriv "
                     '--bounding-set=-all --inh-caps=-all -- "$0" "$@"']  # fmt: skip
    sweep_dir = tmp_path / "refused"
    command = [*no_namespaces, sys.executable, "-m", "jaxnerf.sweep",
               *_args(inputs, sweep_dir, "0"), "--backend=ray", "--ray_address=local"]  # fmt: skip
    result = subprocess.run(
        command, capture_output=True, text=True, cwd=REPO_ROOT, env=_env(inputs), timeout=120
    )
    assert result.returncode == 2, result.stdout + result.stderr
    (error,) = result.stderr.strip().splitlines()
    assert "none can be made here" in error and "max_user_namespaces is 0" in error, error
    assert "--backend=local" in error and "--ray_address=HOST:PORT" in error, error
    assert not sweep_dir.exists() and "Ray" not in result.stdout
