"""Exports the surface of a trained run as a mesh (PLY with vertex colours, and OBJ).

    python -m jaxnerf.mesh --train_dir=runs/lego [--resolution=256] [--threshold=50] \
        [--box=x0,y0,z0,x1,y1,z1] [--nocolors] [--obj] [--out=lego.ply]

Evaluates the density of the run's network (the fine one of the hierarchical
sampler, the occupancy sampler's only one) at the vertices of a resolution^3 grid
over the scene box (the run's grid box unless --box), slab by slab, runs marching
cubes at --threshold and writes train_dir/mesh_<step>.ply (and .obj with --obj).
Each vertex is coloured by the network looking at it down its normal, from outside.
Needs scikit-image: pip install -e '.[mesh]'.
"""

from __future__ import annotations

import functools
import pathlib
import time

import jax
from absl import app, flags

from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, run_main
from jaxnerf.export import surfaces
from jaxnerf.nerf import field_queries
from jaxnerf.nerf.networks import Params
from jaxnerf.nerf.samplers.registry import sampler_for
from jaxnerf.runs.run_folder import define_run_flags, quiet_library_logs, restore_run

# The NeRF paper's own mesh notebook (bmild/nerf, extract_mesh.ipynb) cuts the fine
# network's density of lego at 50 over [-1.2, 1.2]^3: well above the haze of a
# trained Blender scene, well below the density of its solid parts.
DEFAULT_THRESHOLD = 50.0


def surface_network(params: Params, config: Config) -> Params:
    """The network whose field is the scene's, as the run's sampler names it (the
    hierarchical sampler's fine network, else its coarse one; the others' field)."""
    name = sampler_for(config).scene_network(config)
    if name not in params:
        raise ConfigError(
            f"The checkpoint's parameters hold no network {name!r} ({sorted(params)}): "
            "was it written with another --sampler?"
        )
    return params[name]


def parse_box(text: str, config: Config) -> surfaces.Bounds:
    """--box 'x0,y0,z0,x1,y1,z1' (empty: the run's grid_bounds)."""
    if not text.strip():
        return config.grid_bounds
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 6 or not all(a < b for a, b in zip(values[:3], values[3:], strict=True)):
        raise ConfigError(
            f"--box={text!r} must be 'x0,y0,z0,x1,y1,z1' with x0 < x1, y0 < y1 and z0 < z1."
        )
    return tuple(values[:3]), tuple(values[3:])


def export_mesh(
    config: Config,
    params: Params,
    out: pathlib.Path,
    bounds: surfaces.Bounds,
    resolution: int,
    threshold: float,
    colors: bool = True,
    obj: bool = False,
    chunk: int = surfaces.DEFAULT_CHUNK,
) -> surfaces.Mesh:
    """Grid, marching cubes, colours and files of one run's network; prints progress."""
    network = surface_network(params, config)
    compile_config = config.for_rendering()
    density_at = jax.jit(field_queries.density_at, static_argnames=("config",))
    density_fn = functools.partial(density_at, network, config=compile_config)
    start = time.perf_counter()

    def progress(done: int, total: int) -> None:
        elapsed = time.perf_counter() - start
        print(f"[mesh] density grid: {done}/{total} planes ({elapsed:.1f} s)", flush=True)

    grid = surfaces.density_grid(density_fn, bounds, resolution, chunk, progress)
    lowest, highest = float(grid.min()), float(grid.max())
    if not lowest < threshold < highest:
        raise ConfigError(
            f"--threshold={threshold} is crossed by no cell: the density over the box runs "
            f"from {lowest:.4g} to {highest:.4g}; "
            f"{'lower' if threshold >= highest else 'raise'} --threshold into that range."
        )
    mesh = surfaces.extract_mesh(grid, bounds, threshold)
    print(f"[mesh] {len(mesh.vertices)} vertices, {len(mesh.faces)} faces", flush=True)
    rgb = None
    if colors and len(mesh.vertices):
        rgb = surfaces.vertex_colors(
            lambda p, d: field_queries.color_at(network, p, d, compile_config), mesh
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    surfaces.write_ply(out, mesh.vertices, mesh.faces, rgb)
    print(f"[mesh] wrote {out}")
    if obj:
        surfaces.write_obj(out.with_suffix(".obj"), mesh.vertices, mesh.faces)
        print(f"[mesh] wrote {out.with_suffix('.obj')}")
    return mesh


def define_flags() -> None:
    define_run_flags(data_dir=False, chunk_help=None)
    flags.DEFINE_integer("resolution", 256, "Grid vertices per side of the box.")
    flags.DEFINE_float(
        "threshold", DEFAULT_THRESHOLD,
        "Density of the surface (the NeRF paper's mesh notebook: 50 for Blender scenes).",
    )  # fmt: skip
    flags.DEFINE_string(
        "box", "", "Box 'x0,y0,z0,x1,y1,z1' to mesh (empty: the run's --grid_box bounds)."
    )
    flags.DEFINE_boolean("colors", True, "Colour the vertices by the network (PLY only).")
    flags.DEFINE_boolean("obj", False, "Also write an OBJ (no colours) beside the PLY.")
    flags.DEFINE_string("out", "", "PLY path (default: train_dir/mesh_<step>.ply).")
    flags.DEFINE_integer(
        "chunk", surfaces.DEFAULT_CHUNK, "Grid points per density call (bounds the memory)."
    )


def main(argv: list[str]) -> None:
    quiet_library_logs()
    FLAGS = flags.FLAGS
    if FLAGS.resolution < 2 or FLAGS.chunk <= 0:
        raise ConfigError("--resolution must be at least 2 and --chunk positive.")
    config, state = restore_run(FLAGS.train_dir)
    bounds = parse_box(FLAGS.box, config)
    step = int(state.step)
    out = pathlib.Path(FLAGS.out or pathlib.Path(FLAGS.train_dir) / f"mesh_{step}.ply")
    export_mesh(
        config, state.params, out, bounds, FLAGS.resolution, FLAGS.threshold,
        FLAGS.colors, FLAGS.obj, FLAGS.chunk,
    )  # fmt: skip


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
