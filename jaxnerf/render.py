"""Renders a camera path of a trained run into frames, a GIF and (with ffmpeg) an MP4.

    python -m jaxnerf.render --train_dir=runs/fern [--num_frames=120] [--fps=30]

Forward-facing (LLFF) scenes follow the paper's spiral; 360-degree scenes an orbit
at the training cameras' mean elevation and distance. Writes
train_dir/render_<path>_<step>/ with rgb_*, depth_* (colour-mapped, near to far)
and acc_* PNGs, and rgb.gif, depth.gif (and .mp4 files when imageio's ffmpeg plugin
is installed: pip install -e '.[video]').
"""

from __future__ import annotations

import pathlib
import time
import warnings

import imageio.v3 as iio
import numpy as np
from absl import app, flags

from jaxnerf import devices
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, OutputError, run_main
from jaxnerf.export import camera_paths
from jaxnerf.export.images import depth_colors, to_uint8
from jaxnerf.nerf import model
from jaxnerf.runs.run_folder import define_run_flags, quiet_library_logs, restore_run_from_flags
from jaxnerf.scenes import datasets, reading


def path_poses(
    config: Config, split: reading.SceneSplit, num_frames: int
) -> tuple[str, np.ndarray]:
    """The path's name and [num_frames, 4, 4] poses for the run's kind of scene."""
    poses = split.camera_to_worlds.astype(np.float64)
    if config.dataset == "llff" and not config.spherify:
        return "spiral", camera_paths.spiral_path(poses, split.bounds, num_frames)
    if config.dataset == "llff":
        return "orbit", camera_paths.orbit_path(poses, num_frames, world_up=(0.0, 0.0, 1.0))
    return "orbit", camera_paths.orbit_path(poses, num_frames)


def render_path(
    config: Config,
    trained: model.TrainedModel,
    step: int,
    num_frames: int,
    fps: int = 30,
    chunk: int | None = None,
    out_root: str | pathlib.Path | None = None,
    downscale: int = 1,
) -> pathlib.Path:
    """Renders the run's camera path; returns the folder with frames and videos.

    downscale: render frames this many times smaller than the training images
      (same field of view), for quick previews on a CPU.
    """
    split = datasets.load_split(config, "train")
    name, poses = path_poses(config, split, num_frames)
    height, width = split.height // downscale, split.width // downscale
    # Scaling the focal with the image keeps the field of view (NDC uses it too).
    focal = split.focal * (width / split.width)
    out_dir = pathlib.Path(out_root or config.train_dir) / f"render_{name}_{step}"
    out_dir.mkdir(parents=True, exist_ok=True)
    # Depth is shown between the sampling bounds (NDC 0..1 for forward-facing scenes).
    near, far = config.near, config.far
    videos = {"rgb": [], "depth": [], "acc": []}
    mesh = devices.device_mesh()  # Each frame's chunks are split over the devices.
    trained = devices.replicate(trained, mesh)
    start = time.perf_counter()
    for i, pose in enumerate(poses):
        rays = datasets.camera_rays(height, width, focal, pose, config)
        out = model.render_image(trained, rays, config, chunk or config.chunk, mesh)
        depth = depth_colors(out["depth"], out["acc"], near, far)
        frames = {"rgb": out["rgb"], "depth": depth, "acc": out["acc"]}
        for key, frame in frames.items():
            image = to_uint8(frame)
            iio.imwrite(out_dir / f"{key}_{i:03d}.png", image)
            videos[key].append(image)
        elapsed = time.perf_counter() - start
        print(f"[render {name}] frame {i + 1}/{num_frames} ({elapsed / (i + 1):.1f} s/frame)")
    for key in ("rgb", "depth"):
        stack = np.stack(videos[key])
        iio.imwrite(out_dir / f"{key}.gif", stack, duration=1000 / fps, loop=0)
    videos_written = _write_mp4s(
        out_dir, {key: np.stack(videos[key]) for key in ("rgb", "depth")}, fps
    )
    what = "frames, GIFs and MP4s" if videos_written else "frames and GIFs"
    print(f"[render {name}] wrote {num_frames} {what} to {out_dir}")
    return out_dir


def ffmpeg_available() -> bool:
    """Whether imageio can write MP4s (its ffmpeg plugin, imageio-ffmpeg, is installed)."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def even_sided(stack: np.ndarray) -> np.ndarray:
    """[N, H, W, C] -> [N, H + H % 2, W + W % 2, C]: an odd side padded by its edge."""
    pad = ((0, 0), (0, stack.shape[1] % 2), (0, stack.shape[2] % 2)) + ((0, 0),) * (stack.ndim - 3)
    return np.pad(stack, pad, mode="edge")


def _write_mp4s(out_dir: pathlib.Path, stacks: dict[str, np.ndarray], fps: int) -> bool:
    """Writes <key>.mp4 per stack; returns whether it did. Only a missing
    plugin is passed over (the GIFs and frames are there); any other failure of the write
    (a full disk, a codec error) is the user's to know, as an error naming the file."""
    if not ffmpeg_available():
        print("[render] no MP4s: imageio's ffmpeg plugin is missing "
              "(pip install 'imageio[ffmpeg]')")  # fmt: skip
        return False
    for key, stack in stacks.items():
        path = out_dir / f"{key}.mp4"
        try:
            # H.264 in yuv420p needs even sides; imageio would otherwise resize every
            # frame to a multiple of 16 (and warn), so an odd side gets one copied edge row.
            with warnings.catch_warnings():
                # JAX warns of any fork; imageio's ffmpeg child execs at once, which is safe.
                warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
                iio.imwrite(path, even_sided(stack), fps=fps, plugin="FFMPEG", macro_block_size=1)
        except (OSError, RuntimeError, ValueError) as e:
            raise OutputError(
                f"Writing {path} failed ({e}); the frames and GIFs beside it are written."
            ) from e
    return True


def define_flags() -> None:
    define_run_flags()
    flags.DEFINE_integer("num_frames", 120, "Frames on the path.")
    flags.DEFINE_integer("fps", 30, "Frames per second of the videos.")
    flags.DEFINE_integer("downscale", 1, "Render frames N times smaller (a quick preview).")


def main(argv: list[str]) -> None:
    quiet_library_logs()
    FLAGS = flags.FLAGS
    if FLAGS.num_frames <= 0 or FLAGS.fps <= 0 or FLAGS.downscale <= 0:
        raise ConfigError("--num_frames, --fps and --downscale must be positive.")
    config, state = restore_run_from_flags()
    render_path(
        config,
        state.model,
        int(state.step),
        FLAGS.num_frames,
        FLAGS.fps,
        FLAGS.chunk,
        downscale=FLAGS.downscale,
    )


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
