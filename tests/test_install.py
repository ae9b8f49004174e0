"""The package installed as a user installs it (`pip install .`, not editable), used
from a folder that is not the checkout: a sweep of one run, and training with a preset
given by its path. The sweep lives in the package; nothing there reaches experiments/."""

import os
import pathlib
import shutil
import subprocess
import sys
import sysconfig

import pytest

from jaxnerf.scenes import builtin as scene

pytestmark = pytest.mark.slow

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = ["--num_fine_samples=0", "--net_depth=2", "--net_width=16", "--skip_layer=0",
        "--net_width_viewdirs=8", "--num_coarse_samples=8", "--batch_size=64",
        "--chunk=256", "--print_every=2", "--checkpoint_every=2"]  # fmt: skip


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> pathlib.Path:
    """A fresh virtual environment with jaxnerf installed from a wheel of this checkout
    (--no-deps: its dependencies come from the test environment's site-packages, added
    as a plain path, so that this checkout's editable install is not among them)."""
    root = tmp_path_factory.mktemp("installed")
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    purelib = subprocess.run(
        [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    # A path line, not a site folder: the test environment's .pth files (its editable
    # jaxnerf among them) are not run.
    pathlib.Path(purelib, "test_environment.pth").write_text(
        sysconfig.get_paths()["purelib"] + "\n"
    )
    # The package's own files, copied: a build in the checkout would leave build/ there.
    source = root / "source"
    shutil.copytree(REPO_ROOT / "jaxnerf", source / "jaxnerf",
                    ignore=shutil.ignore_patterns("__pycache__"))  # fmt: skip
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(REPO_ROOT / name, source / name)
    result = subprocess.run(
        [python, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--no-index", str(source)],
        capture_output=True, text=True, cwd=root, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    return python


def _run(python: pathlib.Path, cwd: pathlib.Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([python, *args], capture_output=True, text=True, cwd=cwd,
                          env=dict(env, JAX_PLATFORMS="cpu"), timeout=300)  # fmt: skip


def test_the_installed_package_is_no_checkout(installed, tmp_path):
    code = "import jaxnerf, jaxnerf.sweep; print(jaxnerf.__file__)"
    where = _run(installed, tmp_path, "-c", code)
    assert where.returncode == 0, where.stderr
    assert REPO_ROOT not in pathlib.Path(where.stdout.strip()).parents, where.stdout
    missing = _run(installed, tmp_path, "-c", "import experiments")
    assert missing.returncode != 0 and "No module named 'experiments'" in missing.stderr
    # The demo preset (what `python -m jaxnerf.train` runs with no flags) ships with it.
    code = "from jaxnerf import config_flags as c; print(c.DEMO_FLAGFILE, c.demo_preset())"
    demo = _run(installed, tmp_path, "-c", code)
    assert demo.returncode == 0, demo.stderr
    shipped, values = demo.stdout.split(" ", 1)
    assert pathlib.Path(shipped).parent == pathlib.Path(where.stdout.strip()).parent
    assert "'sampler': 'occupancy'" in values


def test_an_installed_sweep_and_training_run_from_another_folder(installed, tmp_path):
    """From a folder of its own: `python -m jaxnerf.sweep` trains and evaluates one run
    of the built-in scene, and `python -m jaxnerf.train` trains with a preset named by
    its path."""
    data_dir = scene.write_builtin_scene(
        tmp_path / "scene", image_size=16, num_train=2, num_val=1, num_test=1
    )
    base = tmp_path / "tiny.flags"
    base.write_text("\n".join([*TINY, "--max_steps=4"]) + "\n")
    sweep = _run(installed, tmp_path, "-m", "jaxnerf.sweep", f"--base={base}",
                 f"--data_dir={data_dir}", "--seeds=0", "--sweep_dir=sweep",
                 "--eval_max_images=1")  # fmt: skip
    assert sweep.returncode == 0, sweep.stdout + sweep.stderr
    assert "Sweep: 1 done" in sweep.stdout, sweep.stdout
    assert len(list((tmp_path / "sweep").glob("*/eval_test_4/metrics.json"))) == 1
    preset = REPO_ROOT / "experiments" / "demo.flags"
    train = _run(installed, tmp_path, "-m", "jaxnerf.train", f"--flagfile={preset}",
                 f"--data_dir={data_dir}", "--train_dir=run", "--max_steps=2", *TINY)  # fmt: skip
    assert train.returncode == 0, train.stdout + train.stderr
    assert (tmp_path / "run" / "checkpoints" / "2").is_dir(), train.stdout
