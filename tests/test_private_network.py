"""jaxnerf/hosts/private_network.py: what a process listens on, read from /proc, and the
loopback-only namespace a private cluster lives in."""

import os
import pathlib
import socket
import subprocess
import sys

import pytest

from jaxnerf.hosts import private_network as network

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


def _listening(family: int, address: str) -> socket.socket:
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.bind((address, 0))
    sock.listen()
    return sock


def _mine(sock: socket.socket) -> network.Listener:
    port = sock.getsockname()[1]
    (found,) = [listener for listener in network.listeners([os.getpid()]) if listener.port == port]
    return found


def test_listeners_are_read_from_the_sockets_of_a_process():
    """Sockets this test opens, found again from /proc with the addresses they answer
    on: loopback alone for 127.0.0.1 and ::1, every address of the namespace for the
    wildcard, which is exposed exactly when the namespace has more than loopback."""
    with (
        _listening(socket.AF_INET, "127.0.0.1") as local,
        _listening(socket.AF_INET, "0.0.0.0") as every,
    ):
        one = _mine(local)
        assert one.bound == "127.0.0.1" and one.reachable == {"127.0.0.1"}
        assert not one.exposed() and one.process and one.pid == os.getpid()
        wildcard = _mine(every)
        assert wildcard.bound == "0.0.0.0" and "127.0.0.1" in wildcard.reachable
        assert wildcard.reachable == {
            a for a in network.local_addresses(os.getpid()) if ":" not in a
        }
        assert wildcard.exposed() == (not network.loopback_only())
    if socket.has_ipv6 and os.path.exists("/proc/net/if_inet6"):
        try:
            six = _listening(socket.AF_INET6, "::1")
        except OSError:
            return  # IPv6 is off on loopback here.
        with six:
            found = _mine(six)
            assert found.bound == "::1" and not found.exposed()


def test_a_fresh_network_namespace_holds_loopback_alone():
    """enter_private_network in a fresh interpreter (as root: a network namespace; else a
    user namespace around one): loopback alone, up, and a wildcard socket there reaches
    loopback only."""
    code = (
        "import socket; from jaxnerf.hosts import private_network as network; "
        "how = network.enter_private_network(); "
        "s = socket.socket(); s.bind(('0.0.0.0', 0)); s.listen(); "
        "(l,) = [l for l in network.listeners([__import__('os').getpid()])]; "
        "c = socket.create_connection(('127.0.0.1', s.getsockname()[1])); "
        "print(how, network.interfaces(), sorted(l.reachable), l.exposed())"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            cwd=REPO_ROOT, timeout=60)  # fmt: skip
    if result.returncode != 0 and "PrivateNetworkError" in result.stderr:
        if os.environ.get("CI"):
            pytest.fail(result.stderr)
        pytest.skip(f"no namespace can be made here: {result.stderr.strip().splitlines()[-1]}")
    assert result.returncode == 0, result.stderr
    how, rest = result.stdout.split(" [", 1)
    assert how in ("a network namespace", "a user and network namespace")
    assert rest.strip() == "'lo'] ['127.0.0.1'] False"
