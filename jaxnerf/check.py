"""Checks a scene folder and prints a summary, without training.

    python -m jaxnerf.check --data_dir=../shared/data/nerf_synthetic/lego
    python -m jaxnerf.check --dataset=llff --data_dir=../shared/data/nerf_llff_data/fern --factor=8
    python -m jaxnerf.check --dataset=deepvoxels --data_dir=path/to/cube
    python -m jaxnerf.check --flagfile=experiments/llff_cpu.flags --data_dir=...

Takes the same flags as jaxnerf.train (those about the data matter) and reads every
split with the readers training and evaluation use, so a problem a run would meet is
reported here first: one message naming the file, exit code 2. A valid scene prints
its image counts, resolution, focal length, near/far and how the cameras are spread,
with warnings for what is valid but looks wrong (e.g. cameras facing away from the
scene), and exits with 0.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from absl import app

from jaxnerf import config_flags
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, run_main
from jaxnerf.nerf import occupancy_grid as grid_lib
from jaxnerf.scenes import capture_report, datasets, reading


@dataclasses.dataclass(frozen=True)
class PoseSpread:
    """Where a set of cameras sit and where they look (OpenGL convention: look = -z).

    distance_min, distance_max: camera centre distance from the world origin.
    spread_deg: the largest angle between a look direction and their mean direction
      (180 when the mean is zero, as for cameras all around a scene).
    aim_deg: [N] angle between each look direction and the direction to the origin.
    origin_depth: [N] depth of the origin along each camera's look direction.
    """

    distance_min: float
    distance_max: float
    spread_deg: float
    aim_deg: np.ndarray
    origin_depth: np.ndarray


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles between rows of unit vectors a, b: [N, 3] -> [N] degrees."""
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def pose_spread(camera_to_worlds: np.ndarray) -> PoseSpread:
    """camera_to_worlds: [N, 4, 4] (or [N, 3, 4]) finite rigid poses."""
    poses = np.asarray(camera_to_worlds, np.float64)
    centres = poses[:, :3, 3]
    looks = -poses[:, :3, 2] / np.linalg.norm(poses[:, :3, 2], axis=-1, keepdims=True)
    distances = np.linalg.norm(centres, axis=-1)
    mean_look = looks.mean(0)
    mean_length = np.linalg.norm(mean_look)
    if mean_length > 1e-6:
        spread = float(_angle_deg(looks, mean_look / mean_length).max())
    else:
        spread = 180.0
    to_origin = -centres / np.maximum(distances, 1e-12)[:, None]
    return PoseSpread(
        distance_min=float(distances.min()),
        distance_max=float(distances.max()),
        spread_deg=spread,
        aim_deg=_angle_deg(looks, to_origin),
        origin_depth=np.sum(-centres * looks, axis=-1),
    )


def load_all_splits(config: Config) -> dict[str, reading.SceneSplit]:
    """Every split of the scene, read as training and evaluation read them."""
    return {name: datasets.load_split(config, name) for name in reading.SPLITS}


def _world_near_far_line(
    config: Config, splits: dict[str, reading.SceneSplit], spread: PoseSpread
) -> str:
    """The near/far used, where the origin lies along the cameras' look directions, and
    for DeepVoxels the reader's bounds (they are --near/--far's defaults there)."""
    line = (
        f"near/far: {config.near:g} / {config.far:g} (--near, --far); the origin lies "
        f"at depth {spread.origin_depth.min():.3g} to {spread.origin_depth.max():.3g} "
        f"along the look directions, up to {spread.aim_deg.max():.1f} deg off-axis."
    )
    if config.dataset == "deepvoxels":
        near, far = next(iter(splits.values())).bounds[0]
        line += (
            f"\nthe cameras' bounds, mean train camera distance -/+ 1 (the NeRF code's rule, "
            f"used when --near/--far are unset): {near:.3g} / {far:.3g}."
        )
    return line


def summarize(config: Config, splits: dict[str, reading.SceneSplit]) -> str:
    """The report printed for a valid scene: a table of splits, then poses and warnings."""
    lines = [f"{config.data_dir} ({config.dataset}, {datasets.resolution_text(config)}) is valid."]
    report = capture_report.read_report(config.data_dir)
    if report is not None:  # A scene jaxnerf.capture posed: how it went.
        lines += capture_report.report_lines(report)
    lines.append(f"{'split':<6} {'images':>6}  {'size':>9}  {'focal':>9}  channels")
    channel_names = {3: "RGB", 4: "RGBA", None: "?"}
    for name, split in splits.items():
        size = f"{split.width}x{split.height}"
        note = " (same images as test)" if config.dataset == "llff" and name == "val" else ""
        lines.append(
            f"{name:<6} {len(split.names):>6}  {size:>9}  {split.focal:>9.2f}  "
            f"{channel_names[split.channels]}{note}"
        )
    warnings = []
    if len({(s.width, s.height) for s in splits.values()}) > 1:
        warnings.append("the splits differ in image size.")
    if config.dataset == "blender" and any(s.channels == 3 for s in splits.values()):
        warnings.append(
            "RGB images without alpha: nothing is composited on the background "
            "(--white_background has no effect on them)."
        )

    all_poses = np.concatenate([s.camera_to_worlds for s in splits.values()])
    spread = pose_spread(all_poses)
    lines.append(
        f"camera centres: {spread.distance_min:.3g} to {spread.distance_max:.3g} from the "
        f"origin; look directions up to {spread.spread_deg:.1f} deg from their mean."
    )
    if config.dataset == "llff":
        bounds = np.concatenate([s.bounds for s in splits.values()])
        lines.append(
            f"scene depth bounds, in the scaled scene: near "
            f"{bounds[:, 0].min():.3g} to {bounds[:, 0].max():.3g}, far "
            f"{bounds[:, 1].min():.3g} to {bounds[:, 1].max():.3g}."
        )
        if config.use_ndc:
            lines.append(
                f"rays in NDC: samples from near {config.near:g} to far {config.far:g} "
                "(--near, --far; 0 is the near plane, 1 infinity)."
            )
            if spread.spread_deg > 90:
                warnings.append(
                    "some cameras look more than 90 deg away from the mean direction: a "
                    "360-degree capture? Forward-facing NDC needs --spherify for it."
                )
        else:
            lines.append(f"near/far: {config.near:g} / {config.far:g} (--near, --far).")
            if config.near > bounds[:, 0].min() or config.far < bounds[:, 1].max():
                warnings.append(
                    f"--near={config.near:g} --far={config.far:g} do not cover the scene's "
                    f"bounds {bounds[:, 0].min():.3g} to {bounds[:, 1].max():.3g}."
                )
    else:
        lines.append(_world_near_far_line(config, splits, spread))
        if np.mean(spread.aim_deg > 90) > 0.5:
            warnings.append(
                "most cameras look away from the origin: poses in the OpenCV convention "
                "(+z forward, +y down)? jaxnerf expects OpenGL/Blender (-z forward, +y up)."
            )
        outside = np.sum((spread.origin_depth < config.near) | (spread.origin_depth > config.far))
        if outside:
            warnings.append(
                f"the origin lies outside [--near, --far] = [{config.near:g}, {config.far:g}] "
                f"for {outside} of {len(all_poses)} cameras; check --near and --far."
            )
    if config.sampler_kind.covers_grid_box:
        frame = "NDC" if config.use_ndc else "contracted" if config.scene_contraction else "world"
        lines.append(
            f"occupancy grid: {config.grid_resolution}^3 cells over "
            f"{grid_lib.box_text(config.grid_bounds)} ({frame} coordinates, --grid_box)."
        )
        if config.use_ndc:
            warnings.extend(datasets.grid_box_warnings(splits["train"], config))
        else:
            warnings.extend(grid_lib.box_warnings(config.grid_bounds, all_poses))
    lines.extend(f"warning: {w}" for w in warnings)
    return "\n".join(lines)


def check_scene(config: Config) -> str:
    """Reads every split of config's scene (raising DataError on bad input); the summary."""
    if not config.data_dir:
        raise ConfigError(
            "--data_dir is required: the scene folder to check (jaxnerf.train without it "
            "uses the built-in scene, which needs no check)."
        )
    return summarize(config, load_all_splits(config))


def main(argv: list[str]) -> None:
    print(check_scene(config_flags.config_from_flags(bounds_reader_of=datasets.bounds_reader_of)))


if __name__ == "__main__":
    config_flags.define_flags()
    app.run(lambda argv: run_main(main, argv))
