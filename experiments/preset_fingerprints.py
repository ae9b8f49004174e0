"""Writes docs/preset_fingerprints.json: what every preset and sweep preset in experiments/
computes, so that a change that should move nothing (a config or sampler redesign) can
be checked to move nothing, bit for bit.

    python -m experiments.preset_fingerprints            # compare with the record
    python -m experiments.preset_fingerprints --write    # record this machine's values

Of each training preset (experiments/*.flags): its config.json's digest, and on a tiny
scene of rays of its own (16x16 cameras made in memory, no files read; forward-facing
ones in NDC) four train steps (steps 0 and 1, then 1024 and 1025, past every occupancy
grid's warm-up and on its update steps), with the preset's every field but
--batch_size (128) and --group_rays (64 where set): the digest of the state after
them, each step's statistics and the digest of a 12x12 view rendered in chunks of 64
rays. Of each sweep preset (experiments/sweeps/*.flags): the folder name (swept values
and config hash) of every run it plans, which decides what an existing sweep folder
resumes; a sweep whose scenes are not on disk is recorded as such.

The digests of the arithmetic depend on the CPU, jax and XLA_FLAGS (XLA compiles for
the CPU it runs on, at the level the flags set), so the record keeps them per machine
(CPU model, family and model, jax, XLA_FLAGS: the test suite sets its own, recorded
with `XLA_FLAGS="<tests/conftest.py's>" python -m experiments.preset_fingerprints
--write`) and a check compares only those of its own machine; the config digests and
the sweeps' run names are the same anywhere. tests/test_preset_fingerprints.py checks
them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import re
import subprocess
import sys
import tempfile
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from jaxnerf import config_flags, devices
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, run_main
from jaxnerf.nerf import model
from jaxnerf.nerf import rays as rays_lib
from jaxnerf.scenes import builtin, datasets, scene_options
from jaxnerf.training import train_step

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
RECORD = REPO_ROOT / "docs" / "preset_fingerprints.json"
PRESETS = REPO_ROOT / "experiments"
SWEEPS = PRESETS / "sweeps"
# The shapes that keep a step of the paper's presets to a second or two on a CPU.
BATCH = 128
GROUP = 64
IMAGE = 16
VIEW = 12
CHUNK = 64
# Steps 0, 1, then two past the grids' warm-ups (at most 256 steps in the presets), on
# a multiple of every --grid_update_every the presets set.
STEPS = (0, 1, 1024, 1025)
# A run's line in the sweep's --dry_run listing: "  3/8 <folder name>  [to run]".
_RUN_LINE = re.compile(r"^  \d+/\d+ \S+  \[")


def machine_key() -> dict[str, str]:
    """What the arithmetic's digests depend on besides the code: the CPU, jax, and
    XLA_FLAGS (the test suite's compile at another optimisation level)."""
    info = devices.machine()
    # Each flag once, in order (pytest's workers add the suite's flags again).
    xla_flags = " ".join(sorted(set(os.environ.get("XLA_FLAGS", "").split())))
    return {"cpu_model": info["cpu_model"], "cpu_generation": info["cpu_generation"],
            "jax": info["jax"], "devices": ",".join(info["devices"]),
            "xla_flags": xla_flags}  # fmt: skip


def preset_config(path: pathlib.Path) -> Config:
    """The preset's config as jaxnerf.train resolves it, less the scene's files: the
    --near/--far of NDC rays where the preset leaves them unset."""
    values = config_flags.read_flagfile(path)
    config = Config(**values)
    if config.use_ndc:
        config = dataclasses.replace(
            config, **{k: v for k, v in scene_options.NDC_BOUNDS.items() if k not in values}
        )
    return config.validate()


def tiny_config(config: Config) -> Config:
    """The preset with the batch of the fingerprint's steps (BATCH, GROUP)."""
    group = min(config.group_rays, GROUP) if config.group_rays else 0
    return dataclasses.replace(config, batch_size=BATCH, group_rays=group)


def _camera(config: Config, image: int, turn: float) -> rays_lib.Rays:
    """A camera of `image` pixels a side: looking down -z from the origin in NDC
    scenes (forward-facing, as LLFF's), else on the built-in scene's orbit."""
    focal = builtin.focal_from_image_size(image)
    if config.use_ndc:
        pose = np.eye(4, dtype=np.float32)[:3]
        pose[0, 3] = 0.1 * turn
    else:
        pose = builtin.orbit_pose(360.0 * turn, 30.0)
    return datasets.camera_rays(image, image, focal, pose, config)


def tiny_scene(config: Config) -> tuple[rays_lib.Rays, np.ndarray]:
    """Four cameras' rays [4 * IMAGE^2] and their pixels, drawn from a fixed numpy seed:
    [N, 3] colours, or [N, 4] premultiplied colours and alpha with --random_background."""
    cameras = [_camera(config, IMAGE, turn) for turn in (0.0, 0.25, 0.5, 0.75)]
    rays = jax.tree.map(lambda *xs: np.concatenate([np.asarray(x).reshape(-1, 3) for x in xs]),
                        *cameras)  # fmt: skip
    generator = np.random.default_rng(0)
    rgb = generator.uniform(size=(rays.origins.shape[0], 3)).astype(np.float32)
    if not config.random_background:
        return rays, rgb
    alpha = generator.uniform(size=(rgb.shape[0], 1)).astype(np.float32)
    return rays, np.concatenate([rgb * alpha, alpha], axis=-1)


def tree_digest(tree: Any) -> str:
    """sha256 of every leaf's path, dtype, shape and bytes."""
    digest = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        array = np.asarray(jax.random.key_data(leaf) if _is_key(leaf) else leaf)
        digest.update(f"{jax.tree_util.keystr(path)}:{array.dtype}:{array.shape};".encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def _is_key(leaf: Any) -> bool:
    return isinstance(leaf, jax.Array) and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def _stat_text(value: Any) -> str:
    """A statistic as exact text: float32 in hex, others as they print."""
    array = np.asarray(value)
    if array.dtype.kind == "f":
        return float(array.astype(np.float64)).hex() if array.size == 1 else tree_digest(array)
    return str(array.tolist())


def arithmetic(config: Config) -> dict[str, Any]:
    """The digests of what the preset computes on the tiny scene (see the docstring)."""
    config = tiny_config(config)
    rays, pixels = tiny_scene(config)
    state = train_step.init_state(config)
    compiled = config.for_compile()
    steps = []
    for number in STEPS:
        state = state.replace(step=jnp.asarray(number, jnp.int32))
        state, stats = train_step.train_step(state, rays, pixels, compiled)
        steps.append({name: _stat_text(value) for name, value in sorted(stats.items())})
    view = jax.tree.map(lambda x: np.asarray(x), _camera(config, VIEW, 0.125))
    image = model.render_image(state.model, view, config, chunk=CHUNK)
    return {"state": tree_digest(state), "steps": steps, "render": tree_digest(image)}


def config_digest(config: Config) -> str:
    return hashlib.sha256(config.to_json().encode()).hexdigest()


def sweep_runs(path: pathlib.Path, root: pathlib.Path = REPO_ROOT) -> dict[str, Any]:
    """The folder names of the runs the sweep preset plans (`python -m jaxnerf.sweep
    --dry_run`, from the repository's root as its commands run), or why it plans none.
    root: the checkout whose jaxnerf plans it (the repository's root by default)."""
    with tempfile.TemporaryDirectory() as folder:
        done = subprocess.run(
            [sys.executable, "-m", "jaxnerf.sweep", f"--flagfile={path}",
             f"--sweep_dir={folder}/sweep", "--dry_run"],
            capture_output=True, text=True, cwd=root, check=False,
        )  # fmt: skip
    if done.returncode != 0:
        why = (done.stderr.strip().splitlines() or ["no message"])[-1]
        # Paths as the preset gives them, wherever the checkout is.
        why = why.removeprefix("jaxnerf: error: ")
        why = why.replace(str(root) + "/", "").replace(str(root.parent) + "/", "../")
        return {"not_planned": why[:200]}
    runs = [line.split()[1] for line in done.stdout.splitlines() if _RUN_LINE.match(line)]
    return {"runs": runs}


def preset_paths() -> list[pathlib.Path]:
    return sorted(PRESETS.glob("*.flags"))


def sweep_paths() -> list[pathlib.Path]:
    return sorted(SWEEPS.glob("*.flags"))


def fingerprints(names: list[str] | None = None, progress=print) -> dict[str, Any]:
    """Every preset's fingerprint (or those named), and every sweep preset's runs."""
    presets, arithmetic_of = {}, {}
    for path in preset_paths():
        if names and path.stem not in names:
            continue
        config = preset_config(path)
        presets[path.stem] = config_digest(config)
        progress(f"{path.stem}: four steps and a view")
        arithmetic_of[path.stem] = arithmetic(config)
    sweeps = {path.stem: sweep_runs(path) for path in sweep_paths() if not names}
    return {"configs": presets, "arithmetic": arithmetic_of, "sweeps": sweeps}


def differences(record: dict[str, Any], found: dict[str, Any]) -> list[str]:
    """What found (fingerprints()) has that differs from the record, one line each:
    the configs and sweeps anywhere, the arithmetic where the record holds this
    machine's."""
    lines = []
    for part in ("configs", "sweeps"):
        for name, value in found[part].items():
            if record[part].get(name) != value:
                lines.append(f"{part} {name}: {record[part].get(name)!r} -> {value!r}")
    mine = next((m for m in record["machines"] if m["machine"] == machine_key()), None)
    if mine is None:
        return lines
    for name, value in found["arithmetic"].items():
        before = mine["presets"].get(name)
        for part in ("state", "render", "steps"):
            if before is None or before[part] != value[part]:
                lines.append(f"arithmetic {name}: its {part} changed")
    return lines


def _commit() -> str:
    done = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"],
                          capture_output=True, text=True, check=False)  # fmt: skip
    dirty = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain", "jaxnerf"],
                           capture_output=True, text=True, check=False).stdout.strip()  # fmt: skip
    return done.stdout.strip() + ("+changes" if dirty else "")


def written(record: dict[str, Any] | None, found: dict[str, Any]) -> dict[str, Any]:
    """The record with found's values, this machine's arithmetic replaced."""
    commit = _commit()
    machines = [m for m in (record or {}).get("machines", []) if m["machine"] != machine_key()]
    machines.append({"machine": machine_key(), "commit": commit,
                     "presets": found["arithmetic"]})  # fmt: skip
    return {
        "what": "experiments/preset_fingerprints.py's docstring",
        "command": "python -m experiments.preset_fingerprints --write",
        "commit": commit,
        "configs": found["configs"],
        "sweeps": found["sweeps"],
        "machines": machines,
    }


def define_flags() -> None:
    flags.DEFINE_bool("write", False, "Record this machine's fingerprints in the record.")
    flags.DEFINE_list("presets", [], "Only these training presets (names without .flags).")


def main(argv: list[str]) -> None:
    del argv
    options = flags.FLAGS
    record = json.loads(RECORD.read_text()) if RECORD.exists() else None
    found = fingerprints(options.presets or None, lambda line: print(line, file=sys.stderr))
    if options.write:
        if options.presets:
            raise ConfigError("--write records every preset: leave --presets out.")
        RECORD.write_text(json.dumps(written(record, found), indent=1, sort_keys=True) + "\n")
        print(f"wrote {RECORD.relative_to(REPO_ROOT)}")
        return
    if record is None:
        raise ConfigError(f"No {RECORD.relative_to(REPO_ROOT)}: run with --write first.")
    lines = differences(record, found)
    if not any(m["machine"] == machine_key() for m in record["machines"]):
        print(f"No arithmetic recorded for {machine_key()}: only configs and sweeps compared.")
    print("\n".join(lines) if lines else "every fingerprint as recorded")
    if lines:
        sys.exit(1)


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
