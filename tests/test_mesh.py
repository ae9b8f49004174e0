"""Mesh export: marching cubes of analytic densities lies on their true surfaces (Chamfer
distance both ways) and is watertight; the slab-by-slab grid is the whole grid; PLY and
OBJ files read back; vertex colours look down the normals; the command runs on a run."""

import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxnerf import mesh as mesh_app
from jaxnerf.errors import ConfigError
from jaxnerf.export import surfaces
from jaxnerf.nerf import encoding, field_queries, networks

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BOUNDS = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
RESOLUTION = 48
CELL = 2.0 / (RESOLUTION - 1)
CELL_DIAGONAL = np.sqrt(3.0) * CELL
THRESHOLD = 50.0


def _density(sdf):
    """A density that crosses THRESHOLD on the zero set of a signed distance."""
    return lambda points: np.maximum(0.0, THRESHOLD - 400.0 * sdf(np.asarray(points, np.float64)))


def _sphere_sdf(p):
    return np.linalg.norm(p - [0.1, -0.05, 0.0], axis=-1) - 0.6


def _torus_sdf(p):  # Major radius 0.55 about z, minor 0.2.
    return np.hypot(np.hypot(p[:, 0], p[:, 1]) - 0.55, p[:, 2]) - 0.2


def _sphere_surface(count):
    """Fibonacci points on the sphere: [count, 3]."""
    i = np.arange(count) + 0.5
    z, phi = 1 - 2 * i / count, np.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z * z)
    return 0.6 * np.stack([r * np.cos(phi), r * np.sin(phi), z], -1) + [0.1, -0.05, 0.0]


def _torus_surface(count):
    u, v = np.meshgrid(*(np.linspace(0, 2 * np.pi, int(count**0.5), endpoint=False),) * 2)
    ring = 0.55 + 0.2 * np.cos(v)
    return np.stack([ring * np.cos(u), ring * np.sin(u), 0.2 * np.sin(v)], -1).reshape(-1, 3)


def _edge_counts(faces):
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    return np.unique(edges, axis=0, return_counts=True)


@pytest.mark.parametrize(
    "sdf, surface, euler",
    [(_sphere_sdf, _sphere_surface, 2), (_torus_sdf, _torus_surface, 0)],
    ids=["sphere", "torus"],
)
def test_marching_cubes_lies_on_the_true_surface_and_is_watertight(sdf, surface, euler):
    grid = surfaces.density_grid(_density(sdf), BOUNDS, RESOLUTION, chunk=5 * RESOLUTION**2)
    mesh = surfaces.extract_mesh(grid, BOUNDS, THRESHOLD)
    assert mesh.vertices.dtype == np.float32 and mesh.faces.dtype == np.int32
    # Every vertex within a tenth of a cell of the surface (the sdf is the distance): the
    # density is linear in it, so what is left is curvature, about cell^2 / (8 radius).
    to_surface = np.abs(sdf(mesh.vertices.astype(np.float64)))
    assert to_surface.max() < 0.1 * CELL
    truth = surface(4096)
    np.testing.assert_allclose(np.abs(sdf(truth)), 0.0, atol=1e-9)
    # Symmetric Chamfer distance between the vertices and dense samples of the surface:
    # below a cell diagonal (vertices lie about half a cell apart, so no less).
    from_truth = cKDTree(mesh.vertices).query(truth)[0]
    from_mesh = cKDTree(truth).query(mesh.vertices)[0]
    assert from_truth.mean() + from_mesh.mean() < CELL_DIAGONAL
    assert from_truth.max() < CELL_DIAGONAL
    # Watertight: every edge in exactly two faces, once each way (consistent winding);
    # and the Euler characteristic of the shape's topology.
    edges, counts = _edge_counts(mesh.faces)
    assert set(counts) == {2}
    directed = np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)
    assert len(mesh.vertices) - len(edges) + len(mesh.faces) == euler
    # Normals point out: along the sdf's gradient, estimated by central differences.
    step = 1e-4
    gradient = np.stack(
        [sdf(mesh.vertices + step * e) - sdf(mesh.vertices - step * e) for e in np.eye(3)], -1
    )
    gradient /= np.linalg.norm(gradient, axis=-1, keepdims=True)
    assert np.sum(mesh.normals * gradient, -1).min() > 0.9
    # Counter-clockwise seen from outside: face normals agree with the vertex normals.
    a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    assert (np.sum(np.cross(b - a, c - a) * mesh.normals[mesh.faces[:, 0]], -1) > 0).mean() > 0.99


def test_a_shape_cut_by_the_box_is_open_and_the_slabs_make_the_whole_grid():
    plane = _density(lambda p: p[:, 2] - 0.3 * p[:, 0] - 0.1)  # z = 0.3 x + 0.1
    grid = surfaces.density_grid(plane, BOUNDS, 20, chunk=3 * 20 * 20)  # 7 slabs, last padded
    xs, ys, zs = np.meshgrid(*(np.linspace(-1, 1, 20, dtype=np.float32),) * 3, indexing="ij")
    points = np.stack([xs, ys, zs], -1).reshape(-1, 3)
    np.testing.assert_array_equal(grid, plane(points).astype(np.float32).reshape(20, 20, 20))
    whole = surfaces.density_grid(plane, BOUNDS, 20, chunk=10**6)
    np.testing.assert_array_equal(grid, whole)
    mesh = surfaces.extract_mesh(grid, BOUNDS, THRESHOLD)
    _, counts = _edge_counts(mesh.faces)
    assert 1 in set(counts)  # Edges on the box's walls border one face only.
    residual = mesh.vertices[:, 2] - 0.3 * mesh.vertices[:, 0] - 0.1
    assert np.abs(residual).max() < 1e-5  # A linear field: marching cubes is exact.


def test_slab_calls_have_one_shape_and_progress_counts_planes():
    shapes, done = [], []

    def field(points):
        shapes.append(points.shape)
        return np.zeros(len(points))

    surfaces.density_grid(
        field, BOUNDS, 10, chunk=4 * 100, progress=lambda d, t: done.append((d, t))
    )
    assert shapes == [(400, 3)] * 3
    assert done == [(4, 10), (8, 10), (10, 10)]


def test_vertex_colors_look_down_the_normals_at_each_vertex():
    grid = surfaces.density_grid(_density(_sphere_sdf), BOUNDS, 16)
    mesh = surfaces.extract_mesh(grid, BOUNDS, THRESHOLD)
    sizes = []

    def color(points, directions):
        sizes.append(len(points))
        return np.concatenate([points[:, :2], directions[:, 2:]], -1)

    rgb = surfaces.vertex_colors(color, mesh, chunk=100)
    assert set(sizes) == {100} and len(mesh.vertices) % 100  # padded last chunk
    expected = np.concatenate([mesh.vertices[:, :2], -mesh.normals[:, 2:]], -1)
    np.testing.assert_array_equal(rgb, expected)


def test_extract_mesh_refuses_a_threshold_no_cell_crosses():
    with pytest.raises(ValueError, match="outside the grid's range"):
        surfaces.extract_mesh(np.zeros((4, 4, 4), np.float32), BOUNDS, 1.0)


def _read_ply(path):
    data = path.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    lines = header.decode("ascii").splitlines()
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    counts = {line.split()[1]: int(line.split()[2]) for line in lines if line.startswith("element")}
    names = [line.split()[-1] for line in lines if line.startswith("property ")]
    kinds = {"float": "<f4", "uchar": "u1"}
    fields = [(line.split()[2], kinds[line.split()[1]]) for line in lines
              if line.startswith("property ") and "list" not in line]  # fmt: skip
    assert names[-1] == "vertex_indices"
    vertex = np.frombuffer(body, np.dtype(fields), counts["vertex"])
    rest = np.frombuffer(body[vertex.nbytes :], np.uint8)
    faces = rest.reshape(counts["face"], 13)
    assert (faces[:, 0] == 3).all()
    return vertex, faces[:, 1:].copy().view("<i4")


def test_ply_and_obj_read_back(tmp_path):
    rng = np.random.default_rng(0)
    vertices = rng.normal(size=(7, 3)).astype(np.float32)
    faces = rng.integers(0, 7, size=(5, 3)).astype(np.int32)
    colors = rng.uniform(size=(7, 3)).astype(np.float32)
    surfaces.write_ply(tmp_path / "m.ply", vertices, faces, colors)
    vertex, read_faces = _read_ply(tmp_path / "m.ply")
    np.testing.assert_array_equal(np.stack([vertex[a] for a in "xyz"], -1), vertices)
    rgb = np.stack([vertex[c] for c in ("red", "green", "blue")], -1)
    np.testing.assert_array_equal(rgb, np.round(colors * 255).astype(np.uint8))
    np.testing.assert_array_equal(read_faces, faces)
    surfaces.write_ply(tmp_path / "plain.ply", vertices, faces)
    assert _read_ply(tmp_path / "plain.ply")[0].dtype.names == ("x", "y", "z")
    surfaces.write_obj(tmp_path / "m.obj", vertices, faces)
    lines = (tmp_path / "m.obj").read_text().splitlines()
    v = np.array([line.split()[1:] for line in lines if line.startswith("v ")], np.float32)
    f = np.array([line.split()[1:] for line in lines if line.startswith("f ")], np.int64)
    np.testing.assert_array_equal(v, vertices)
    np.testing.assert_array_equal(f - 1, faces)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.obj", "m.ply", "plain.ply"]


@pytest.mark.slow
def test_color_at_is_the_networks_colour_along_one_ray(tiny_run):
    cfg, state = tiny_run
    params = state.params["fine"]
    points = jnp.linspace(-1.0, 1.0, 30)[:, None] * jnp.array([[0.3, 0.5, -0.2]])
    direction = jnp.array([0.6, 0.0, -0.8])
    color_at = jax.jit(field_queries.color_at, static_argnums=3)
    rgb = color_at(params, points, jnp.tile(direction, (30, 1)), cfg.for_compile())
    # The MLP's per-ray path: 30 samples of one ray, its direction encoded once.
    enc = encoding.positional_encoding(points, cfg.num_freqs_xyz, cfg.include_input)
    dirs = encoding.positional_encoding(direction[None], cfg.num_freqs_dir, cfg.include_input)
    raw_rgb, _ = jax.jit(networks.make_mlp(cfg).apply)({"params": params}, enc[None], dirs)
    np.testing.assert_allclose(rgb, jax.nn.sigmoid(raw_rgb[0]), atol=1e-6)
    other = color_at(params, points, jnp.tile(-direction, (30, 1)), cfg.for_compile())
    assert not np.allclose(rgb, other)  # The view direction matters.


@pytest.mark.slow
def test_mesh_command_writes_a_ply_and_refuses_an_uncrossed_threshold(tiny_run, tmp_path):
    cfg, state = tiny_run
    density = jax.jit(field_queries.density_at, static_argnames="config")
    grid = surfaces.density_grid(
        lambda p: density(state.params["fine"], p, config=cfg.for_compile()),
        cfg.grid_bounds, 32,
    )  # fmt: skip
    # The median of the cells above the least density (after 150 steps ReLU leaves
    # many cells at exactly 0), so that some cells lie on each side of it.
    threshold = float(np.median(grid[grid > grid.min()]))
    assert grid.min() < threshold < grid.max()
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=REPO_ROOT)
    command = [sys.executable, "-m", "jaxnerf.mesh", f"--train_dir={cfg.train_dir}",
               "--resolution=32", "--obj"]  # fmt: skip
    done = subprocess.run(
        [*command, f"--threshold={threshold!r}"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    out = os.path.join(cfg.train_dir, "mesh_2.ply")
    vertex, faces = _read_ply(pathlib.Path(out))
    assert f"[mesh] wrote {out}" in done.stdout
    assert f"{len(vertex)} vertices, {len(faces)} faces" in done.stdout and len(faces) > 0
    assert vertex.dtype.names[3:] == ("red", "green", "blue")
    assert os.path.isfile(os.path.join(cfg.train_dir, "mesh_2.obj"))
    # A threshold above every cell: refused, saying which way to move it (a ConfigError,
    # which every app prints as one line with exit code 2: test_cli.py).
    with pytest.raises(ConfigError, match=r"--threshold=1e\+30 is crossed by no cell.*lower"):
        mesh_app.export_mesh(cfg, state.params, tmp_path / "never.ply", cfg.grid_bounds, 32, 1e30)
    assert not (tmp_path / "never.ply").exists()
