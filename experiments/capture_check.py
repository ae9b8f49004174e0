"""Training on captured poses against training on the true ones.

    python -m experiments.capture_check --out=/tmp/capture_check [--seeds=0,1]

Renders the textured built-in scene from a 360 orbit of 32 known cameras (256x256),
poses the photos with `python -m jaxnerf.capture`, and trains the same short run
(experiments/capture_poses.flags) on three scenes made of the same photos and split:

- captured: the poses structure from motion recovered (the capture's own scene);
- true: the cameras the photos were rendered from;
- swapped: the true poses with every training photo given its neighbour's pose (one
  view's spacing, 11 degrees, off): how large a pose error this run can see.

Writes capture_check.md and .csv into --out: test PSNR/SSIM of each (mean ± std over the
seeds), the differences to the true poses and the capture's pose errors. Every step
runs an app in its own process, as a user would; finished steps are skipped on a rerun.
"""

from __future__ import annotations

import csv
import json
import pathlib
import statistics
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
from absl import app, flags

from jaxnerf import devices
from jaxnerf.errors import ConfigError, run_main
from jaxnerf.reports import seed_noise
from jaxnerf.reports.run_folders import newest_test_metrics, training_seconds
from jaxnerf.scenes import blender_reader, builtin, capture_layouts, ray_tracer

SIZE = 256
TEST_EVERY = 8
PRESET = pathlib.Path(__file__).with_name("capture_poses.flags")
SCENES = ("captured", "true", "swapped")


def orbit_poses(count: int = 32) -> list[np.ndarray]:
    """count [4, 4] cameras around the scene, their elevation wavering between 15 and
    35° (a capture's cameras are never on one circle)."""
    return [builtin.orbit_pose(2 * np.pi * k / count, np.deg2rad(25 + 10 * np.sin(3 * k)))
            for k in range(count)]  # fmt: skip


def write_photos(
    folder: pathlib.Path, poses: list[np.ndarray], size: int = SIZE, backdrop: float = 0.5
) -> list[str]:
    """The textured scene from each camera on a uniform backdrop (grey by default, 1.0
    white), as size x size 8-bit PNGs."""
    folder.mkdir(parents=True, exist_ok=True)
    focal = builtin.focal_from_image_size(size)
    names = []
    for k, pose in enumerate(poses):
        names.append(f"view_{k:03d}.png")
        if (folder / names[-1]).is_file():
            continue
        rgba = ray_tracer.render_scene_image(pose, size, size, focal, supersample=1, textured=True)
        rgb = rgba[..., :3] * rgba[..., 3:] + backdrop * (1.0 - rgba[..., 3:])
        iio.imwrite(folder / names[-1], np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8))
    return names


def swapped_poses(poses: np.ndarray) -> np.ndarray:
    """The poses with each training view's pose taken from the next training view."""
    held_out = set(capture_layouts.held_out_indices(len(poses), TEST_EVERY).tolist())
    train = [i for i in range(len(poses)) if i not in held_out]
    out = poses.copy()
    out[train] = poses[np.roll(train, 1)]
    return out


def write_reference_scenes(out: pathlib.Path, names: list[str], poses: np.ndarray) -> None:
    """The true-pose and swapped-pose scenes, in the layout the capture writes."""
    focal = builtin.focal_from_image_size(SIZE)
    for scene, scene_poses in (("true", poses), ("swapped", swapped_poses(poses))):
        folder = out / scene
        if not (folder / "transforms_test.json").is_file():
            folder.mkdir(parents=True, exist_ok=True)
            capture_layouts.write_blender(folder, names, out / "photos", scene_poses, SIZE,
                                          focal, TEST_EVERY)  # fmt: skip


def run_app(args: list[str]) -> None:
    """One app in its own process, its output shown; a failure stops the check."""
    print("$ python -m " + " ".join(args), flush=True)
    done = subprocess.run([sys.executable, "-m", *args])
    if done.returncode != 0:
        raise ConfigError(f"python -m {' '.join(args)} failed (exit code {done.returncode}).")


def capture_errors(out: pathlib.Path, poses: np.ndarray) -> dict[str, float]:
    """The captured scene's largest rotation and centre errors against the truth, after
    the similarity alignment (degrees; % of the cameras' distance), and its focal's."""
    estimated, true = [], []
    for split in ("train", "test"):
        s = blender_reader.load_blender(out / "captured", split)
        estimated += list(s.camera_to_worlds)
        true += [poses[int(pathlib.Path(n).stem.split("_")[-1])] for n in s.names]
        focal = s.focal
    rotation, centre, _ = capture_layouts.pose_errors(np.array(estimated, float), np.stack(true))
    distance = float(np.linalg.norm(np.stack(true)[:, :3, 3], axis=-1).mean())
    return {
        "max_rotation_deg": float(rotation.max()),
        "max_centre_percent": float(100 * centre.max() / distance),
        "focal_percent": float(100 * (focal / builtin.focal_from_image_size(SIZE) - 1)),
    }


def train_all(out: pathlib.Path, seeds: list[int]) -> dict[str, list[dict]]:
    """Trains (or finds trained) the preset on each scene and seed; their test metrics."""
    results = {scene: [] for scene in SCENES}
    for seed in seeds:
        for scene in SCENES:
            run = out / "runs" / f"{scene}_seed{seed}"
            if newest_test_metrics(run) is None:
                run_app(["jaxnerf.train", f"--flagfile={PRESET}", f"--data_dir={out / scene}",
                         f"--train_dir={run}", f"--seed={seed}"])  # fmt: skip
            found = newest_test_metrics(run)
            if found is None:
                raise ConfigError(f"{run} holds no test evaluation after training.")
            results[scene].append({**found[1], "train_seconds": training_seconds(run)})
    return results


def _spread(values: list[float], digits: int) -> str:
    """'m ± s' over the seeds (the mean alone for one seed)."""
    found = seed_noise.spread(values)
    if found.std is None:
        return f"{found.mean:.{digits}f}"
    return f"{found.mean:.{digits}f} ± {found.std:.{digits}f}"


def report(out: pathlib.Path, results: dict[str, list[dict]], errors: dict, seeds) -> list[str]:
    """capture_check.md's lines (also written to capture_check.csv)."""
    true_psnr = statistics.fmean(m["psnr"] for m in results["true"])
    lines = [
        "# Training on captured poses against the true poses",
        "",
        f"The preset experiments/capture_poses.flags on 32 views of the textured built-in "
        f"scene ({SIZE}x{SIZE} photos, trained at 64x64; every {TEST_EVERY}th view held out "
        f"for the test), seeds {','.join(map(str, seeds))}. The capture's largest errors: "
        f"{errors['max_rotation_deg']:.2f}° rotation, {errors['max_centre_percent']:.2f}% of "
        f"the camera distance for the centres, focal {errors['focal_percent']:+.2f}%.",
        "",
        "| poses | test PSNR↑ | test SSIM↑ | Δ PSNR to the true poses |",
        "|---|---|---|---|",
    ]
    rows = []
    for scene in SCENES:
        psnr = [m["psnr"] for m in results[scene]]
        ssim = [m["ssim"] for m in results[scene]]
        delta = statistics.fmean(psnr) - true_psnr
        lines.append(f"| {scene} | {_spread(psnr, 2)} | {_spread(ssim, 3)} | {delta:+.2f} |")
        rows.append([scene, statistics.fmean(psnr), statistics.fmean(ssim), delta, len(psnr)])
    with (out / "capture_check.csv").open("w", newline="") as f:
        csv.writer(f).writerows([["poses", "psnr", "ssim", "delta_psnr", "seeds"], *rows])
    return lines + ["", timing_line(results), ""]


def timing_line(results: dict[str, list[dict]]) -> str:
    """The runs' median training time and the machine their evaluations ran on."""
    runs = [m for scene in SCENES for m in results[scene]]
    seconds = [m["train_seconds"] for m in runs if m.get("train_seconds") is not None]
    machines = sorted({devices.machine_line(m["machine"]) for m in runs if m.get("machine")})
    where = "; ".join(machines) if machines else "a machine the runs did not record"
    if not seconds:
        return f"Trained on {where}; no training time recorded."
    return (
        f"Training took {statistics.median(seconds):.0f} s a run (median of {len(seconds)}; "
        f"compilation in, validation renders out), on {where}."
    )


def define_flags() -> None:
    flags.DEFINE_string("out", None, "Folder for the photos, the scenes, the runs and the report.")
    flags.DEFINE_string("seeds", "0", "Training seeds, e.g. 0,1,2.")
    flags.mark_flag_as_required("out")


def main(argv: list[str]) -> None:
    FLAGS = flags.FLAGS
    try:
        seeds = [int(s) for s in FLAGS.seeds.split(",")]
    except ValueError:
        raise ConfigError(f"--seeds={FLAGS.seeds}: integers separated by commas.") from None
    out = pathlib.Path(FLAGS.out)
    poses = np.stack(orbit_poses())
    names = write_photos(out / "photos", list(poses))
    if not (out / "captured" / "transforms_test.json").is_file():
        run_app(["jaxnerf.capture", f"--images={out / 'photos'}", f"--out={out / 'captured'}"])
    write_reference_scenes(out, names, poses)
    errors = capture_errors(out, poses)
    lines = report(out, train_all(out, seeds), errors, seeds)
    (out / "capture_check.md").write_text("\n".join(lines))
    (out / "capture_errors.json").write_text(json.dumps(errors, indent=2) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
