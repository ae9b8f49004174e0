"""The options of a run over several processes and hosts (a part of the one Config,
jaxnerf/config.py composes it): where the processes meet, not what they compute."""

from __future__ import annotations

import dataclasses

from jaxnerf.errors import ConfigError
from jaxnerf.option_rules import option


@dataclasses.dataclass(frozen=True)
class HostOptions:
    """The processes' and hosts' fields of Config."""

    # Several hosts (docs/training.md, "Several devices and hosts"): where the processes meet, not
    # what they compute: the global batch is the same whatever the process count (see
    # jaxnerf/training/ray_store.py), and each process has its own --process_id.
    coordinator_address: str = option(
        "",
        "host:port of process 0 for a multi-process run (empty: one process; 'auto': "
        "detect the cluster, e.g. SLURM or Open MPI).",
        resume="safe",
        compiled=False,
        compared_on_resume=False,
    )
    num_processes: int = option(
        0,
        "Processes of a multi-process run (0: from the cluster).",
        resume="safe",
        compiled=False,
        compared_on_resume=False,
    )
    process_id: int = option(
        -1,
        "This process's index, 0..num_processes-1 (-1: from the cluster).",
        resume="safe",
        compiled=False,
        compared_on_resume=False,
    )

    def check_hosts(self) -> None:
        if self.num_processes < 0 or self.process_id < -1:
            raise ConfigError(
                f"--num_processes must be >= 0 and --process_id >= -1 (got {self.num_processes}, "
                f"{self.process_id}); 0 and -1 mean 'from the cluster environment'."
            )
        address = self.coordinator_address
        if not address and (self.num_processes > 1 or self.process_id > 0):
            raise ConfigError(
                "--num_processes/--process_id need --coordinator_address=host:port (the address "
                "of process 0, the same for every process) or --coordinator_address=auto."
            )
        if not address or address == "auto":
            return
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit():
            raise ConfigError(
                f"--coordinator_address={address!r} must be host:port (e.g. 10.0.0.1:1234) or auto."
            )
        if not 0 <= self.process_id < self.num_processes:
            raise ConfigError(
                f"--coordinator_address={address} needs --num_processes >= 1 and --process_id in "
                f"0..num_processes-1 (got {self.num_processes}, {self.process_id}): one command "
                "per process, each with its own --process_id."
            )
