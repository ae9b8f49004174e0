"""The Ray backend's driver side without a cluster: why an attempt is retried, the stop
that cannot reach its board, and a local cluster whose head does not start."""

import os
import pathlib
import socket
import threading
import types

import pytest

from experiments import local_cluster
from jaxnerf.errors import ConfigError
from jaxnerf.sweep import ray_connect
from jaxnerf.sweep.ray_attempts import NodeDeclaredDead, retry_reason
from jaxnerf.sweep.ray_backend import RayBackend

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")


def test_an_attempt_is_retried_for_a_lost_process_or_node_and_says_which():
    exceptions = ray.exceptions
    oom = exceptions.OutOfMemoryError("Task was killed due to the node running low on memory.")
    assert retry_reason(oom, exceptions, True) == (
        "Ray's memory monitor killed its worker (out of memory)"
    )
    for lost in (exceptions.NodeDiedError("node 3f2a is dead"), exceptions.LocalRayletDiedError(),
                 NodeDeclaredDead("node 3f2a91c0 is dead to Ray")):  # fmt: skip
        assert retry_reason(lost, exceptions, None) == "its node was lost"
    crashed = exceptions.WorkerCrashedError()
    assert retry_reason(crashed, exceptions, False) == "its node was lost"
    assert retry_reason(crashed, exceptions, True) == "its Ray worker process died (its node lives)"
    # Faults no new attempt mends: the task's own error, a cancelled task.
    assert retry_reason(ValueError("bad spec"), exceptions, True) is None
    assert retry_reason(exceptions.TaskCancelledError(), exceptions, True) is None


class _Board:
    def __init__(self, reachable: bool):
        self.reachable = reachable
        self.request = types.SimpleNamespace(remote=lambda: "request-ref")


def _backend(reachable: bool) -> tuple[RayBackend, list]:
    """A RayBackend with two running attempts, over a stand-in for Ray that records
    cancels and whose board answers or not."""
    cancelled = []

    def get(ref, timeout=None):
        if not board.reachable:
            raise ray.exceptions.GetTimeoutError("the board did not answer")
        return 1

    board = _Board(reachable)
    backend = RayBackend.__new__(RayBackend)
    backend.ray = types.SimpleNamespace(
        get=get, cancel=lambda ref, force=False: cancelled.append((ref, force))
    )
    backend.board = board
    backend._lock = threading.Lock()
    backend._running = {"run-a": "ref-a", "run-b": "ref-b"}
    backend._stopping = False
    return backend, cancelled


def test_a_stop_that_cannot_reach_the_board_cancels_the_tasks():
    """A reachable board relays the stop (each trainer checkpoints and exits); one that
    does not answer within BOARD_SECONDS has the running tasks cancelled, rather than
    left training."""
    backend, cancelled = _backend(reachable=True)
    assert backend.interrupt(True) == 2 and cancelled == [] and backend._stopping
    backend, cancelled = _backend(reachable=False)
    assert backend.interrupt(True) == 2
    assert sorted(cancelled) == [("ref-a", True), ("ref-b", True)]


def test_a_local_cluster_whose_head_does_not_start_leaves_nothing_behind(monkeypatch, tmp_path):
    """`ray start` failing at once: RuntimeError naming the head, and the namespace's
    holder process and the cluster's folder are gone."""
    fails = tmp_path / "ray"
    fails.write_text("#!/bin/sh\necho 'no ray here' >&2\nexit 1\n")
    fails.chmod(0o755)
    monkeypatch.setattr(local_cluster, "RAY", str(fails))
    made = []
    real_init = local_cluster.LocalCluster.__init__

    def recording_init(self, *args, **kwargs):
        made.append(self)
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(local_cluster.LocalCluster, "__init__", recording_init)
    try:
        with pytest.raises(RuntimeError, match="node head did not start: no ray here"):
            local_cluster.LocalCluster(cpus_per_node=1)
    except local_cluster.NoPrivateNetwork as e:
        pytest.skip(str(e)) if not os.environ.get("CI") else pytest.fail(str(e))
    (cluster,) = made
    assert cluster.holder.poll() is not None and not cluster.nodes
    assert not pathlib.Path(cluster.temp).exists()


def test_a_named_cluster_that_does_not_answer_is_one_error():
    """--ray_address=host:port is tried before Ray is asked: nothing listening there is
    one line naming the flag and what to do, at once rather than after Ray's retries."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        closed = probe.getsockname()[1]  # Bound, never listening: connections refused.
        with pytest.raises(ConfigError) as caught:
            ray_connect.check_reachable(f"127.0.0.1:{closed}", seconds=5)
    message = str(caught.value)
    assert f"--ray_address=127.0.0.1:{closed}: nothing answers there" in message
    assert "ray start --head" in message and "\n" not in message
    with socket.socket() as head:
        head.bind(("127.0.0.1", 0))
        head.listen()
        ray_connect.check_reachable(f"127.0.0.1:{head.getsockname()[1]}")  # No error.
    ray_connect.check_reachable("auto")  # Ray's own forms are Ray's to resolve.
