"""Your own photos or a phone video as a scene jaxnerf trains on, posed by COLMAP's
structure from motion (pycolmap, on the CPU; `pip install -e '.[capture]'`).

    python -m jaxnerf.capture --images=photos/ --out=scenes/mug
    python -m jaxnerf.capture --video=mug.mp4 --num_frames=60 --out=scenes/mug

Steps: (video) frames sampled evenly, the sharpest of each neighbourhood kept; SIFT
features, one shared camera (--camera_model; distortion models are undistorted before
writing), exhaustive matching for photos and sequential for video (--matcher),
incremental mapping with --seed, the largest model kept (jaxnerf/scenes/sfm.py). Then the
layout (--layout, or by how the cameras look: forward-facing -> LLFF, 360 -> Blender;
jaxnerf/scenes/capture_layouts.py): LLFF's poses_bounds.npy (near/far from the depths of the
points each image sees), images/ and images_N/; or Blender's transforms_*.json, the
scene turned so that up is +z, centred on what the cameras look at and scaled so that
they stand 4 from it, every --test_every-th image held out. Images that did not
register are listed in capture.json and left out. capture.json reports the counts,
the reprojection error, the camera, the layout and why; `jaxnerf.check` prints it.
"""

from __future__ import annotations

import json
import math
import pathlib
import shutil
import time

import imageio.v3 as iio
import numpy as np
from absl import app, flags

from jaxnerf.errors import ConfigError, DataError, run_main
from jaxnerf.scenes import capture_layouts, sfm
from jaxnerf.scenes.capture_report import REPORT, report_lines
from jaxnerf.scenes.reading import IMAGE_SUFFIXES, list_files, list_images

COLMAP_FOLDER = "colmap"
FRAMES_FOLDER = "frames"
LAYOUTS = ("auto", "llff", "blender")


def define_flags() -> None:
    flags.DEFINE_string("images", None, "Folder of photos (PNG or JPEG) of one static scene.")
    flags.DEFINE_string("video", None, "A video file instead (read with imageio's ffmpeg plugin).")
    flags.DEFINE_string("out", None, "Scene folder to write (new, empty, or an earlier capture).")
    flags.DEFINE_integer("num_frames", 60, "Video: frames kept, the sharpest of each stretch.")
    flags.DEFINE_enum(
        "camera_model", "SIMPLE_PINHOLE", list(sfm.CAMERA_MODELS),
        "COLMAP camera model shared by all images; the distortion models (SIMPLE_RADIAL, "
        "RADIAL, OPENCV) are undistorted before writing.",
    )  # fmt: skip
    flags.DEFINE_enum(
        "matcher", "auto", ["auto", *sfm.MATCHERS],
        "Feature matching; auto: exhaustive for photos, sequential for video.",
    )  # fmt: skip
    flags.DEFINE_enum(
        "layout", "auto", list(LAYOUTS),
        "Output layout; auto: llff when the cameras look the same way (within "
        f"{capture_layouts.FORWARD_FACING_MAX_DEG:g} degrees), else blender.",
    )  # fmt: skip
    flags.DEFINE_integer("seed", 0, "Random seed of COLMAP's RANSAC and mapper.")
    flags.DEFINE_integer("test_every", 8, "Blender layout: every N-th image is held out.")
    flags.DEFINE_integer(
        "num_threads", 1,
        "CPU threads for COLMAP (-1: all). One is reproducible bit for bit; more are faster, "
        "and the poses then differ between runs in their last digits.",
    )  # fmt: skip


def sharpness(image: np.ndarray) -> float:
    """The variance of the Laplacian of an image's grey values (larger: sharper)."""
    grey = image[..., :3].astype(np.float64).mean(-1) if image.ndim == 3 else image.astype(float)
    lap = (grey[1:-1, :-2] + grey[1:-1, 2:] + grey[:-2, 1:-1] + grey[2:, 1:-1]
           - 4.0 * grey[1:-1, 1:-1])  # fmt: skip
    return float(lap.var())


def choose_frames(scores: list[float], count: int) -> list[int]:
    """The sharpest frame of each of `count` even stretches of the video (all frames
    when it has no more)."""
    if len(scores) <= count:
        return list(range(len(scores)))
    stretches = np.array_split(np.arange(len(scores)), count)
    return [int(s[np.argmax([scores[i] for i in s])]) for s in stretches]


def _frames(video: pathlib.Path):
    try:
        yield from iio.imiter(video, plugin="FFMPEG")
    except (OSError, ValueError, RuntimeError, ImportError) as e:
        if isinstance(e, ImportError):
            raise ConfigError(
                "Reading video needs imageio's ffmpeg plugin: pip install -e '.[capture]'."
            ) from None
        raise DataError(f"Cannot read the video {video} ({e}).") from None


def extract_frames(video: pathlib.Path, count: int, folder: pathlib.Path, log=print) -> list[str]:
    """Writes the chosen frames of the video as PNGs into folder; returns their names.
    Two passes: the sharpness of every frame, then the chosen ones written."""
    if not video.is_file():
        raise DataError(f"--video={video}: no such file.")
    scores = [sharpness(frame) for frame in _frames(video)]
    if not scores:
        raise DataError(f"The video {video} holds no frames that imageio can decode.")
    chosen = set(choose_frames(scores, count))
    log(f"[capture] {len(scores)} frames in {video}; keeping {len(chosen)}, the sharpest of "
        "each stretch")  # fmt: skip
    folder.mkdir(parents=True)
    names = []
    for i, frame in enumerate(_frames(video)):
        if i in chosen:
            name = f"frame_{i:05d}.png"
            iio.imwrite(folder / name, np.asarray(frame)[..., :3])
            names.append(name)
    return names


# Phone and camera formats a capture meets that imageio reads without extra plugins
# only in part or not at all: refused with how to convert them.
UNREAD_PHOTO_SUFFIXES = (".heic", ".heif", ".dng", ".cr2", ".nef", ".arw")


def _image_names(folder: pathlib.Path) -> list[str]:
    if not folder.is_dir():
        raise DataError(f"--images={folder}: no such folder.")
    names = [p.name for p in list_images(folder)]
    unreadable = list_files(folder, UNREAD_PHOTO_SUFFIXES)
    if unreadable:
        raise DataError(
            f"{folder} holds {len(unreadable)} photos this cannot read ({unreadable[0].name}, "
            f"...); convert them to JPEG first, e.g. `heif-convert` (Debian's "
            f"libheif-examples) or ImageMagick's `mogrify -format jpg *.HEIC`, or set an "
            f"iPhone's camera to 'Most Compatible', and give that folder."
        )
    if len(names) < sfm.MIN_IMAGES:
        raise DataError(
            f"{folder} holds {len(names)} images ({', '.join(IMAGE_SUFFIXES)}); structure from "
            f"motion needs at least {sfm.MIN_IMAGES}, and 20-100 overlapping photos work best."
        )
    return names


def prepare_out(out: pathlib.Path) -> None:
    """An empty out folder: made, or emptied when it holds an earlier capture. Refuses a
    folder that holds anything else."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out={out} is a file; name a folder.")
    if out.is_dir() and any(out.iterdir()):
        if not (out / REPORT).is_file():
            raise ConfigError(
                f"--out={out} holds files that are no capture of jaxnerf's (no {REPORT}); "
                "name a new or empty folder."
            )
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def write_scene(result: sfm.SfmResult, out: pathlib.Path, layout: str, test_every: int) -> dict:
    """Writes the layout (chosen if 'auto'); returns the report's part about it."""
    chosen, why = capture_layouts.choose_layout(result.camera_to_worlds)
    if layout != "auto":
        chosen, why = layout, f"--layout={layout} (auto would say: {why})"
    focal = 0.5 * (result.fx + result.fy)
    part = {"layout": chosen, "why": why, "dataset_flag": f"--dataset={chosen}"}
    if chosen == "llff":
        bounds = capture_layouts.depth_bounds(result.camera_to_worlds, result.points,
                                              result.visible)  # fmt: skip
        rows = capture_layouts.llff_rows(result.camera_to_worlds, result.height, result.width,
                                         focal, bounds)  # fmt: skip
        folders = capture_layouts.write_llff(out, result.names, result.image_dir, rows)
        part.update(folders=folders, near=float(bounds[:, 0].min()), far=float(bounds[:, 1].max()))
    else:
        poses, transform = capture_layouts.normalize_360(result.camera_to_worlds)
        counts = capture_layouts.write_blender(out, result.names, result.image_dir, poses,
                                               result.width, focal, test_every)  # fmt: skip
        part.update(splits=counts, world_from_colmap=transform.tolist())
    return part


def capture(
    out: pathlib.Path,
    images: pathlib.Path | None = None,
    video: pathlib.Path | None = None,
    num_frames: int = 60,
    camera_model: str = "SIMPLE_PINHOLE",
    matcher: str = "auto",
    layout: str = "auto",
    seed: int = 0,
    test_every: int = 8,
    num_threads: int = 1,
    log=print,
) -> dict:
    """The whole capture (module docstring); returns the report written to capture.json."""
    if (images is None) == (video is None):
        raise ConfigError("Give --images=FOLDER or --video=FILE (one of them).")
    if layout not in LAYOUTS:
        raise ConfigError(f"--layout={layout}: one of {', '.join(LAYOUTS)}.")
    if num_frames < sfm.MIN_IMAGES or test_every < 2:
        raise ConfigError(f"--num_frames must be >= {sfm.MIN_IMAGES} and --test_every >= 2.")
    sfm.import_pycolmap()  # Before anything is written.
    prepare_out(out)
    (out / REPORT).write_text("{}\n")  # Marks the folder as a capture from here on.
    start = time.perf_counter()
    if video is not None:
        image_dir = out / FRAMES_FOLDER
        names = extract_frames(video, num_frames, image_dir, log)
        source = {"video": str(video), "frames_kept": len(names)}
    else:
        image_dir, names = images, _image_names(images)
        source = {"images": str(images)}
    matcher = matcher if matcher != "auto" else ("sequential" if video else "exhaustive")
    work = sfm.fresh_work_dir(out / COLMAP_FOLDER)
    result = sfm.run_sfm(image_dir, names, work, camera_model, matcher, seed, num_threads, log)
    sfm_seconds = time.perf_counter() - start
    report = {
        **source,
        "images_given": len(names),
        "images_registered": len(result.names),
        "unregistered": list(result.unregistered),
        "models": result.num_models,
        "mean_reprojection_error_px": result.mean_reprojection_error,
        "camera_model": camera_model,
        "matcher": matcher,
        "seed": seed,
        "width": result.width,
        "height": result.height,
        "focal_px": 0.5 * (result.fx + result.fy),
        "fx": result.fx,
        "fy": result.fy,
        "principal_point": [result.cx, result.cy],
        "field_of_view_x_deg": math.degrees(2 * math.atan(0.5 * result.width / result.fx)),
        "points": int(len(result.points)),
        **write_scene(result, out, layout, test_every),
        "seconds": round(time.perf_counter() - start, 1),
        "sfm_seconds": round(sfm_seconds, 1),
    }
    (out / REPORT).write_text(json.dumps(report, indent=2) + "\n")
    return report


def main(argv: list[str]) -> None:
    FLAGS = flags.FLAGS
    if not FLAGS.out:
        raise ConfigError("--out=FOLDER is required: where the scene is written.")
    out = pathlib.Path(FLAGS.out)
    report = capture(
        out,
        images=pathlib.Path(FLAGS.images) if FLAGS.images else None,
        video=pathlib.Path(FLAGS.video) if FLAGS.video else None,
        num_frames=FLAGS.num_frames,
        camera_model=FLAGS.camera_model,
        matcher=FLAGS.matcher,
        layout=FLAGS.layout,
        seed=FLAGS.seed,
        test_every=FLAGS.test_every,
        num_threads=FLAGS.num_threads,
    )
    print("\n".join(report_lines(report)))
    llff = report["layout"] == "llff"
    preset = "llff_cpu_occupancy" if llff else "blender_cpu_occupancy"
    width = suggested_width(report["width"], report["height"], 504 if llff else 200)
    print(
        f"Wrote {out} in {report['seconds']:.0f} s. Next:\n"
        f"  python -m jaxnerf.check --data_dir={out} {report['dataset_flag']}\n"
        f"  python -m jaxnerf.train --flagfile=experiments/{preset}.flags --data_dir={out} "
        f"{report['dataset_flag'] + ' ' if llff else ''}--image_width={width} --train_dir=runs/"
        f"{out.name}"
    )


def suggested_width(width: int, height: int, at_most: int) -> int:
    """The largest width <= at_most that an integer factor gives of width x height."""
    for factor in range(1, width + 1):
        if width % factor == 0 and height % factor == 0 and width // factor <= at_most:
            return width // factor
    return width


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
