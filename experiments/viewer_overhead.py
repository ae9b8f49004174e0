"""How much `jaxnerf.train --viewer` slows training, with and without a browser watching.

    python -m experiments.viewer_overhead [--steps=100] [--repeats=2] [--out=viewer_overhead.json]

Trains the built-in scene with the demo preset for --steps steps from scratch (each run in
a fresh folder; the compiled programs are shared through a persistent compilation cache)
in turn: without the viewer, with --viewer and a headless Chromium tab open on it (its
camera still, so frames come from the parameters handed over every few seconds), and,
in the first repeat, with --viewer and no tab. Reports each run's median rays/s over
the progress lines after the first two (compilation, the page's load and the renderer's
compilation fall in those) and the medians per kind of run; the browser runs on the same
machine. Needs viser and Chromium (Debian: apt-get install chromium).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile

from absl import app, flags

from jaxnerf.errors import run_main


def define_flags() -> None:
    """The flags, defined only when run as a script (tests import the module)."""
    flags.DEFINE_integer("steps", 100, "Training steps per run.")
    flags.DEFINE_integer("repeats", 2, "Runs of each kind.")
    flags.DEFINE_string("out", "viewer_overhead.json", "Where the results are written.")


CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--enable-unsafe-swiftshader", "--window-size=1280,800",
]  # fmt: skip
PRINT_EVERY = 20
_PROGRESS = re.compile(r"^step (\d+)/\d+ .* (\d+) rays/s")


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def run_once(steps: int, viewer: bool, browser: bool, env: dict) -> dict:
    """One training run; its rays/s per progress line and their steady median."""
    train_dir, profile = tempfile.mkdtemp(prefix="viewer-overhead-"), tempfile.mkdtemp()
    port = _free_port()
    command = [
        sys.executable, "-u", "-m", "jaxnerf.train", f"--max_steps={steps}", "--noeval_at_end",
        f"--print_every={PRINT_EVERY}", f"--checkpoint_every={steps}", f"--train_dir={train_dir}",
    ]  # fmt: skip
    if viewer:
        command += ["--viewer", f"--viewer_port={port}"]
    trainer = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               env=env)  # fmt: skip
    chromium, rates = None, []
    for line in trainer.stdout:
        if browser and line.startswith("Viewer of the current parameters"):
            chromium = subprocess.Popen(
                [shutil.which("chromium") or "chromium", *CHROMIUM_FLAGS,
                 f"--user-data-dir={profile}", f"http://127.0.0.1:{port}/"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )  # fmt: skip
        if match := _PROGRESS.match(line):
            rates.append((int(match[1]), int(match[2])))
    trainer.wait()
    if chromium is not None:
        chromium.terminate()
        chromium.wait()
    shutil.rmtree(train_dir, ignore_errors=True)
    shutil.rmtree(profile, ignore_errors=True)
    if trainer.returncode != 0 or len(rates) < 3:
        raise RuntimeError(f"training failed (exit {trainer.returncode}): {' '.join(command)}")
    steady = [rate for step, rate in rates if step > 2 * PRINT_EVERY]
    return {"rays_per_sec": rates, "median": statistics.median(steady)}


def main(argv: list[str]) -> None:
    del argv
    FLAGS = flags.FLAGS
    cache = tempfile.mkdtemp(prefix="viewer-overhead-cache-")
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")  # fmt: skip
    kinds = {"no viewer": (False, False), "viewer, browser open": (True, True)}
    results: dict[str, list] = {name: [] for name in [*kinds, "viewer, no browser"]}
    for repeat in range(FLAGS.repeats):
        plan = dict(kinds)
        if repeat == 0:
            plan["viewer, no browser"] = (True, False)
        for name, (viewer, browser) in plan.items():
            result = run_once(FLAGS.steps, viewer, browser, env)
            results[name].append(result)
            print(f"{name}: {result['median']:.0f} rays/s {result['rays_per_sec']}", flush=True)
    shutil.rmtree(cache, ignore_errors=True)
    summary = {name: statistics.median(r["median"] for r in runs) for name, runs in results.items()}
    base = summary["no viewer"]
    for name, rate in summary.items():
        print(f"{name}: median {rate:.0f} rays/s ({rate / base - 1:+.1%} against no viewer)")
    with open(FLAGS.out, "w") as f:
        json.dump({"steps": FLAGS.steps, "runs": results, "median": summary}, f, indent=2)
    print(f"wrote {FLAGS.out}")


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
