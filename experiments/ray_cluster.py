"""A Ray cluster of several nodes on this machine, to try or measure --backend=ray.

    python -m experiments.ray_cluster --nodes=2 --cpus_per_node=1 --command="python -m \\
        jaxnerf.sweep --flagfile=experiments/sweeps/smoke.flags --backend=ray \\
        --ray_address={address} --ray_cpus_per_run=1"

starts a head and --nodes - 1 more nodes (`ray start --block`, each its own process
session, each with --cpus_per_node CPUs and one `sweep_slot` resource per CPU), runs
the command with {address} replaced by the head's, prints its wall time, and stops
every node it started by its session id. The nodes and the command run in a network
namespace that holds only loopback (as root a network namespace, as any other user a
user namespace around one), so nothing they open is reachable from another machine
(Ray binds every interface whatever --node-ip-address says), with a fresh token of
their own; where no namespace can be made it starts nothing and says why. The tests
(tests/test_cluster_sweeps.py) start their clusters with LocalCluster too.
"""

from __future__ import annotations

import shlex
import subprocess
import sys
import time

from absl import app, flags

from experiments.local_cluster import LocalCluster, NoPrivateNetwork
from jaxnerf.errors import ConfigError, run_main


def define_flags() -> None:
    flags.DEFINE_integer("nodes", 2, "Nodes of the cluster, the head included.")
    flags.DEFINE_integer("cpus_per_node", 1, "CPUs (and sweep_slot resources) of each node.")
    flags.DEFINE_string(
        "command", "", "The command to run beside the cluster; {address} is the head's."
    )


def main(argv: list[str]) -> None:
    """Runs --command beside a cluster of --nodes nodes; exits with its exit code."""
    FLAGS = flags.FLAGS
    command = shlex.split(FLAGS.command)
    if not command:
        raise ConfigError('--command is required, e.g. --command="python -m jaxnerf.sweep ..."')
    if FLAGS.nodes < 1 or FLAGS.cpus_per_node < 1:
        raise ConfigError("--nodes and --cpus_per_node must be >= 1.")
    try:
        cluster = LocalCluster(FLAGS.cpus_per_node)
    except NoPrivateNetwork as e:
        raise ConfigError(
            f"experiments.ray_cluster {e}, and starts no cluster that other machines could "
            "reach. Sweep with --backend=local (the same results on one machine) instead."
        ) from None
    except (RuntimeError, OSError) as e:
        raise ConfigError(f"experiments.ray_cluster: the cluster did not start: {e}") from None
    try:
        for i in range(1, FLAGS.nodes):
            try:
                cluster.add_node(f"node{i + 1}")
            except RuntimeError as e:
                raise ConfigError(f"experiments.ray_cluster: {e}") from None
        print(
            f"{FLAGS.nodes} node(s) of {FLAGS.cpus_per_node} CPU(s) at {cluster.address}, "
            "in a loopback-only network namespace",
            flush=True,
        )
        command = [part.replace("{address}", cluster.address) for part in command]
        began = time.monotonic()
        code = subprocess.run([*cluster.ns, *command], env=cluster.env).returncode
        print(f"{shlex.join(command)}: exit {code} after {time.monotonic() - began:.1f} s")
    finally:
        cluster.close()
    sys.exit(code)


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
