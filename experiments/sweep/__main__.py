"""`python -m experiments.sweep`: forwards to `python -m jaxnerf.sweep`, where the sweep
now lives (installed with the package), for one release; says so once."""

import os
import runpy
import sys

if __name__ == "__main__":
    # The private cluster's namespace executes the sweep again: one notice, not two.
    if "JAXNERF_PRIVATE_NETWORK" not in os.environ:
        print(
            "experiments.sweep moved to jaxnerf.sweep: run `python -m jaxnerf.sweep` "
            "(the same flags); this forwarding goes in the next release.",
            file=sys.stderr,
            flush=True,
        )
    runpy.run_module("jaxnerf.sweep", run_name="__main__", alter_sys=True)
