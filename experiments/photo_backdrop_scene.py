"""An object scene of someone else's in front of a photo: a scene with a background that
is not the built-in one, written in the Blender layout.

    python -m experiments.photo_backdrop_scene \\
        --object=../shared/data/nerf_synthetic/lego \\
        --photo=../shared/data/nerf_llff_data/fern/images_8/image000.png \\
        --out=scenes/lego_fern_backdrop

The object's RGBA views (a Blender-layout scene such as lego) are composited, by their
alpha, over a sphere about the origin papered on the inside with the photo
(ray_tracer.photo_backdrop_color: tiled 4 times around and twice from pole to pole,
mirrored at the seams), of a radius three times the training cameras' mean distance
unless --radius says. The backdrop is seen through each pixel from the scene's own
cameras, --supersample^2 rays a pixel; nothing of the object changes. Every training
view is kept; --val_views and --test_views evenly spaced views of those splits (the
test split of lego has 200: 25 keep its evaluation short on a CPU). Every pixel of the
result is opaque: a 360-degree capture with a room behind the object, for
experiments/unbounded_cpu.flags and docs/unbounded.md.
"""

from __future__ import annotations

import json
import pathlib
import time

import imageio.v3 as iio
import numpy as np
from absl import app, flags

from jaxnerf.errors import ConfigError, DataError, run_main
from jaxnerf.nerf import rays as rays_lib
from jaxnerf.scenes import blender_reader, ray_tracer, reading

SPLITS = ("train", "val", "test")


def define_flags() -> None:
    flags.DEFINE_string("object", None, "A Blender-layout scene with RGBA images.")
    flags.DEFINE_string("photo", None, "The image that papers the backdrop (any RGB(A)).")
    flags.DEFINE_string("out", None, "Scene folder to write (new or empty).")
    flags.DEFINE_float("radius", 0.0, "The backdrop's radius (0: 3x the cameras' distance).")
    flags.DEFINE_integer("val_views", 8, "Validation views kept, evenly spaced (0: all).")
    flags.DEFINE_integer("test_views", 25, "Test views kept, evenly spaced (0: all).")
    flags.DEFINE_integer("supersample", 2, "Backdrop rays per pixel along each axis.")


def backdrop_image(
    pose: np.ndarray, height: int, width: int, focal: float, photo: np.ndarray,
    radius: float, supersample: int,
) -> np.ndarray:  # fmt: skip
    """The backdrop [height, width, 3] seen by a camera (pose [3 or 4, 4]), the mean of
    supersample^2 rays evenly spread over each pixel."""
    total = np.zeros((height * width, 3))
    offsets = (np.arange(supersample) + 0.5) / supersample
    rotation, origin = pose[:3, :3], pose[:3, 3]
    base = np.asarray(rays_lib.camera_directions(height, width, focal, False), np.float64)
    for dy in offsets:
        for dx in offsets:
            shifted = base + np.asarray([dx / focal, -dy / focal, 0.0])
            directions = (shifted @ rotation.T).reshape(-1, 3)
            directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
            origins = np.broadcast_to(origin, directions.shape)
            total += ray_tracer.photo_backdrop_color(origins, directions, photo, radius)
    return (total / supersample**2).reshape(height, width, 3)


def _read_photo(path: pathlib.Path) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"--photo={path}: no such file.")
    image, _ = reading.read_image(path, "--photo")
    return np.asarray(image[..., :3], np.float64)


def write_scene(
    object_dir: pathlib.Path, photo: np.ndarray, out: pathlib.Path, radius: float,
    views: dict[str, int], supersample: int,
) -> dict:  # fmt: skip
    """Writes the composite scene; returns {split: views written} and the radius."""
    written = {}
    for split in SPLITS:  # Training first: its cameras give the default radius.
        meta = json.loads((object_dir / f"transforms_{split}.json").read_text())
        scene = blender_reader.load_blender(object_dir, split, white_background=False)
        if radius <= 0:
            centres = scene.camera_to_worlds[:, :3, 3]
            radius = 3.0 * float(np.mean(np.linalg.norm(centres, axis=-1)))
        if scene.alpha is None or float(scene.alpha.min()) >= 1.0:
            raise DataError(
                f"--object={object_dir}: the {split} images have no transparent pixels, "
                "so nothing of a backdrop would show; give a scene with RGBA images."
            )
        keep = reading.evenly_spaced_or_all(len(scene.names), views.get(split, 0))
        (out / split).mkdir(parents=True, exist_ok=True)
        height, width = scene.images.shape[1:3]
        frames = []
        start = time.perf_counter()
        for n, index in enumerate(keep):
            pose = np.asarray(scene.camera_to_worlds[index], np.float64)
            backdrop = backdrop_image(pose, height, width, scene.focal, photo, radius, supersample)
            alpha = scene.alpha[index][..., None]
            rgb = scene.images[index] + (1.0 - alpha) * backdrop  # images: on black.
            pixels = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
            iio.imwrite(out / split / f"r_{n}.png", pixels, extension=".png")
            frame = dict(meta["frames"][int(index)])
            frame["file_path"] = f"./{split}/r_{n}"
            frames.append(frame)
        new_meta = {key: value for key, value in meta.items() if key != "frames"}
        new_meta["frames"] = frames
        (out / f"transforms_{split}.json").write_text(json.dumps(new_meta, indent=4) + "\n")
        written[split] = len(keep)
        print(f"  {split}: {len(keep)} views in {time.perf_counter() - start:.0f} s", flush=True)
    return {"views": written, "radius": radius}


def main(argv: list[str]) -> None:
    del argv
    FLAGS = flags.FLAGS
    for name in ("object", "photo", "out"):
        if not getattr(FLAGS, name):
            raise ConfigError(f"--{name} is required (see python -m {__spec__.name} --help).")
    if FLAGS.supersample < 1:
        raise ConfigError(f"--supersample must be at least 1, got {FLAGS.supersample}.")
    object_dir, out = pathlib.Path(FLAGS.object), pathlib.Path(FLAGS.out)
    if not (object_dir / "transforms_train.json").is_file():
        raise DataError(
            f"--object={object_dir}: no transforms_train.json (a Blender-layout scene)."
        )
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"--out={out} is not empty; name a new folder.")
    photo = _read_photo(pathlib.Path(FLAGS.photo))
    views = {"val": FLAGS.val_views, "test": FLAGS.test_views}
    result = write_scene(object_dir, photo, out, FLAGS.radius, views, FLAGS.supersample)
    counts = "/".join(str(result["views"][split]) for split in SPLITS)
    print(f"Wrote {out} ({counts} views, backdrop radius {result['radius']:.2f}). Train it with:\n"
          f"  python -m jaxnerf.train --flagfile=experiments/unbounded_cpu.flags "
          f"--data_dir={out} --train_dir=runs/{out.name}")  # fmt: skip


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
