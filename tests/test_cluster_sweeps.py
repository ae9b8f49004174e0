"""experiments.sweep --backend=ray on a real two-node Ray cluster that the tests start.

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

import csv
import json
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest

from experiments.ray_cluster import LocalCluster, NoPrivateNetwork, kill_session, session_pids
from experiments.sweep.plan import prepare
from experiments.sweep.report import TIMING_COLUMNS
from jaxnerf.runs.attempt_fence import STALE_EXIT_CODE, read_attempt
from jaxnerf.scenes import builtin as scene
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
        [sys.executable, "-m", "experiments.sweep", *_args(inputs, local_dir), "--parallel=2",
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
    command = [*cluster.ns, sys.executable, "-m", "experiments.sweep",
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


def _finish(proc: subprocess.Popen, timeout: float = 240) -> str:
    try:
        output, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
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


def test_a_ray_sweep_stopped_and_resumed_over_two_nodes_equals_the_local_one(
    inputs, cluster, local_sweep
):
    """SIGTERM to the driver while its runs train on both nodes: the trainers checkpoint,
    the sweep exits 130 and says how to resume; the same command again resumes them (on
    whichever node) and gives the local backend's results, bit for bit."""
    sweep_dir = inputs["root"] / "ray"
    proc = _ray_sweep(inputs, cluster, sweep_dir)
    deadline = time.monotonic() + 180
    try:
        # A run trains past its first checkpoint.
        while not any(_training(run_dir) for run_dir in sweep_dir.glob("*__*")):
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "the runs never checkpointed"
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        stopped_output = _finish(proc, timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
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
    try:
        victim = _training_on(proc, sweep_dir, "second")
        cluster.lose("second")
        output = _finish(proc, timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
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
    try:
        output = _finish(proc, timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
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
    try:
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
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, output
    reason = "its Ray worker process died (its node lives)"
    _check_retried(victim, output, local_sweep, sweep_dir, "head", reason)


def test_a_private_cluster_listens_on_loopback_and_keeps_its_token_to_itself(
    inputs, local_sweep, tmp_path
):
    """--ray_address=local: the sweep starts its own cluster in a loopback-only network
    namespace, with a token of its own outside ~/.ray, probes it and stops it. (Its run,
    one the baseline finished, is skipped: the other tests train on Ray.)"""
    one = ["num_freqs_xyz=0"]
    sweep_dir = inputs["root"] / "ray_private"
    (finished,) = [p for p in local_sweep.glob("num_freqs_xyz=0,seed=0__*")]
    shutil.copytree(finished, sweep_dir / finished.name)
    home = tmp_path / "home"
    home.mkdir()
    env = dict(_env(inputs), HOME=str(home))
    env.pop("RAY_AUTH_TOKEN_PATH", None)
    command = [sys.executable, "-m", "experiments.sweep",
               *_args(inputs, sweep_dir, "0", grid=one), "--backend=ray",
               "--ray_address=local", "--ray_cpus_per_run=1"]  # fmt: skip
    proc = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO_ROOT,
        env=env, start_new_session=True,
    )  # fmt: skip
    try:
        output = _finish(proc)
        deadline = time.monotonic() + 10
        while session_pids(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = session_pids(proc.pid)
    finally:
        kill_session(proc.pid)  # Whatever of the cluster the driver started is left.
    assert proc.returncode == 0, output
    assert "1 node(s) of a private cluster on this machine, listening on loopback only" in output
    assert "skipped, finished" in output and not list((sweep_dir / ".probe").iterdir())
    assert not (home / ".ray").exists()
    assert not left, left  # The driver stopped the cluster it started.
