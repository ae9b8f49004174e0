"""Writes docs/test_suite.json, the record of the README's figures for the test suite:
how many tests pass and skip, and how long the README's test command takes, the whole
suite and the part not marked slow.

    python -m experiments.suite_time [--out=docs/test_suite.json]

Runs `python -m pytest -q -n 2 tests` and then the same with `-m "not slow"`, each
once, alone (time them with nothing else running: the figures are wall-clock), and
records the counts pytest reports, the seconds each took, the CPU, jax and Ray.
"""

from __future__ import annotations

import json
import pathlib
import re
import subprocess
import sys
import time

from absl import app, flags

from jaxnerf import devices
from jaxnerf.errors import ConfigError, run_main

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
COMMAND = [sys.executable, "-m", "pytest", "-q", "-n", "2", "-p", "no:cacheprovider", "tests"]
# pytest's last line: "696 passed, 4 skipped, 1 warning in 416.38s (0:06:56)".
_COUNT = re.compile(r"(\d+) (passed|skipped|failed|errors?)")


def run_suite(extra: list[str]) -> dict:
    """One run of the suite (with extra pytest arguments): its counts and seconds."""
    start = time.monotonic()
    done = subprocess.run(COMMAND + extra, cwd=REPO_ROOT, capture_output=True, text=True,
                          check=False)  # fmt: skip
    seconds = time.monotonic() - start
    last = (done.stdout.strip().splitlines() or [""])[-1]
    counts = {kind.rstrip("s"): int(n) for n, kind in _COUNT.findall(last)}
    if done.returncode != 0 or counts.get("failed") or counts.get("error"):
        raise ConfigError(f"The suite did not pass ({last!r}): fix it before timing it.")
    return {"passed": counts.get("passed", 0), "skipped": counts.get("skipped", 0),
            "seconds": round(seconds, 1)}  # fmt: skip


def _versions() -> dict:
    import ray

    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True,
                            text=True, check=False).stdout.strip()  # fmt: skip
    return {"machine": devices.machine(), "ray": ray.__version__, "commit": commit}


def define_flags() -> None:
    flags.DEFINE_string("out", str(REPO_ROOT / "docs" / "test_suite.json"), "Record to write.")


def main(argv: list[str]) -> None:
    del argv
    print("The whole suite...", flush=True)
    whole = run_suite([])
    print(f"  {whole}\nThe tests not marked slow...", flush=True)
    fast = run_suite(["-m", "not slow"])
    print(f"  {fast}", flush=True)
    record = {
        **_versions(),
        "command": "python -m experiments.suite_time",
        "suite_command": " ".join(["python"] + COMMAND[1:]),
        "whole": whole,
        "not_slow": fast,
    }
    pathlib.Path(flags.FLAGS.out).write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {flags.FLAGS.out}")


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
