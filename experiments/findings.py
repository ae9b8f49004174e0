"""`python -m experiments.findings` forwards to `python -m jaxnerf.sweep.findings`, where it
now lives (installed with the package), for one release, and says so."""

import runpy
import sys

if __name__ == "__main__":
    print(
        "experiments.findings moved to jaxnerf.sweep.findings: run "
        "`python -m jaxnerf.sweep.findings` (the same flags); this forwarding goes in "
        "the next release.",
        file=sys.stderr,
        flush=True,
    )
    runpy.run_module("jaxnerf.sweep.findings", run_name="__main__", alter_sys=True)
