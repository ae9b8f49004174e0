"""Every preset computes what docs/preset_fingerprints.json recorded before the config
and sampler redesign (experiments/preset_fingerprints.py): its config anywhere, its
sweeps' run names where their scenes are, and on the recorded machine the arithmetic
of one preset of each sampler (the script checks them all)."""

import dataclasses
import json
import os

import numpy as np
import pytest

from experiments import preset_fingerprints as fingerprints
from tests.conftest import REPO_ROOT

RECORD = json.loads(fingerprints.RECORD.read_text())
# One preset of each sampler: what `python -m jaxnerf.train` runs (occupancy), the
# paper's sampler on the same scene, the background preset (proposal).
CHECKED_HERE = ("demo", "demo_hierarchical", "unbounded_cpu")


def test_the_record_holds_every_preset_and_sweep_preset():
    presets = {p.stem for p in fingerprints.preset_paths()}
    assert set(RECORD["configs"]) == presets
    assert set(RECORD["sweeps"]) == {p.stem for p in fingerprints.sweep_paths()}
    for machine in RECORD["machines"]:
        assert set(machine["presets"]) == presets, machine["machine"]
    assert set(CHECKED_HERE) <= presets


@pytest.mark.parametrize("path", fingerprints.preset_paths(), ids=lambda p: p.stem)
def test_a_presets_config_is_as_recorded(path):
    config = fingerprints.preset_config(path)
    assert fingerprints.config_digest(config) == RECORD["configs"][path.stem]


def _sweep_flags(path) -> dict:
    """A sweep preset's flags, the repeatable ones as lists (the presets write one
    --name=value a line)."""
    repeatable = ("grid", "variant", "set")
    values: dict = {name: [] for name in repeatable}
    for line in path.read_text().splitlines():
        name, _, value = line.removeprefix("--").partition("=")
        if not line.startswith("--"):
            continue
        if name in repeatable:
            values[name].append(value)
        else:
            values[name] = value
    return values


def _planned(path, folder) -> dict:
    """The run names the sweep plans, in this process (the script asks the CLI)."""
    from jaxnerf.errors import ConfigError
    from jaxnerf.sweep import plan

    flags = _sweep_flags(path)
    try:
        planned = plan.prepare(
            folder, base=flags.get("base", ""), grid=flags["grid"], variants=flags["variant"],
            sets=flags["set"], seeds=flags.get("seeds", ""), data_dir=flags.get("data_dir", ""),
            eval_max_images=int(flags.get("eval_max_images", 0)),
            scenes=flags.get("scenes", ""), scenes_dir=flags.get("scenes_dir", ""),
        )  # fmt: skip
    except ConfigError as error:
        return {"not_planned": str(error)}
    return {"runs": [run.name for run in planned.runs]}


def test_the_sweep_presets_plan_the_recorded_runs(tmp_path, monkeypatch):
    """Their run folders' names (swept values and config hash) decide what an existing
    sweep folder resumes: a redesign must not rename one."""
    monkeypatch.chdir(REPO_ROOT)  # The presets' paths start at the repository's root.
    compared = []
    for path in fingerprints.sweep_paths():
        recorded, found = RECORD["sweeps"][path.stem], _planned(path, tmp_path / path.stem)
        if "runs" in recorded and "not_planned" in found:
            # Only a scene that is not on this machine may keep a sweep from planning.
            assert "no such folder" in found["not_planned"], (path.stem, found)
            if os.environ.get("CI") and "../shared/data" in found["not_planned"]:
                pytest.fail(f"{path.stem}: {found['not_planned']} (CI has ../shared/data)")
            continue
        assert found.get("runs") == recorded.get("runs"), path.stem
        compared.append(path.stem)
    assert {"smoke", "findings_demo"} <= set(compared)


def _this_machine() -> dict:
    mine = [m for m in RECORD["machines"] if m["machine"] == fingerprints.machine_key()]
    if not mine:
        pytest.skip(
            f"docs/preset_fingerprints.json holds no arithmetic of {fingerprints.machine_key()} "
            "(XLA's arithmetic is the CPU's): python -m experiments.preset_fingerprints --write "
            "at a commit whose fingerprints are known good records it"
        )
    return mine[0]


@pytest.mark.slow
@pytest.mark.parametrize("name", CHECKED_HERE)
def test_a_preset_of_each_sampler_computes_as_recorded(name):
    recorded = _this_machine()["presets"][name]
    found = fingerprints.arithmetic(fingerprints.preset_config(REPO_ROOT / "experiments" /
                                                               f"{name}.flags"))  # fmt: skip
    assert found["steps"] == recorded["steps"]
    assert (found["state"], found["render"]) == (recorded["state"], recorded["render"])


def test_a_digest_sees_one_ulp_a_path_and_a_dtype():
    values = np.linspace(0, 1, 7, dtype=np.float32)
    nudged = values.copy()
    nudged[3] = np.nextafter(nudged[3], np.float32(2))
    digest = fingerprints.tree_digest
    assert digest({"a": values}) == digest({"a": values.copy()})
    assert digest({"a": values}) != digest({"a": nudged})
    assert digest({"a": values}) != digest({"b": values})
    assert digest({"a": values}) != digest({"a": values.astype(np.float64)})


def test_a_changed_field_or_step_is_reported():
    config_name = next(iter(RECORD["configs"]))
    changed = {**RECORD["configs"], config_name: "0" * 64}
    found = {"configs": changed, "sweeps": RECORD["sweeps"], "arithmetic": {}}
    assert fingerprints.differences(RECORD, found) == [
        f"configs {config_name}: {RECORD['configs'][config_name]!r} -> {'0' * 64!r}"
    ]
    # A config of another field value digests differently.
    path = REPO_ROOT / "experiments" / "demo.flags"
    config = fingerprints.preset_config(path)
    other = dataclasses.replace(config, grid_decay=0.5)
    assert fingerprints.config_digest(other) != fingerprints.config_digest(config)
