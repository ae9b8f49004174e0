"""`python -m experiments.paper_table` forwards to `python -m jaxnerf.sweep.paper_table`, where it
now lives (installed with the package), for one release, and says so."""

import runpy
import sys

if __name__ == "__main__":
    print(
        "experiments.paper_table moved to jaxnerf.sweep.paper_table: run "
        "`python -m jaxnerf.sweep.paper_table` (the same flags); this forwarding goes in "
        "the next release.",
        file=sys.stderr,
        flush=True,
    )
    runpy.run_module("jaxnerf.sweep.paper_table", run_name="__main__", alter_sys=True)
