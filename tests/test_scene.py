"""Tests for the built-in analytic scene (jaxnerf.scenes.builtin)."""

from __future__ import annotations

import json
import pathlib

import imageio.v3 as iio
import numpy as np
import pytest

from jaxnerf.scenes import builtin, ray_tracer

SIZE = 16
COUNTS = {"train": 4, "val": 3, "test": 5}


def _write(out_dir: pathlib.Path, seed: int = 0) -> pathlib.Path:
    return builtin.write_builtin_scene(
        out_dir,
        seed=seed,
        image_size=SIZE,
        num_train=COUNTS["train"],
        num_val=COUNTS["val"],
        num_test=COUNTS["test"],
    )


def _load_poses(root: pathlib.Path, split: str) -> np.ndarray:
    meta = json.loads((root / f"transforms_{split}.json").read_text())
    return np.array([f["transform_matrix"] for f in meta["frames"]], dtype=np.float64)


@pytest.fixture(autouse=True)
def _no_home_cache(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Whatever a test (or a bug) falls back to, it must not write into the real home cache.
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("JAXNERF_CACHE", str(tmp_path / "env_cache"))


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    return _write(tmp_path_factory.mktemp("scene") / "seed0")


def test_json_structure_and_images(written: pathlib.Path) -> None:
    for split, count in COUNTS.items():
        meta = json.loads((written / f"transforms_{split}.json").read_text())
        assert set(meta) == {"camera_angle_x", "frames"}
        assert meta["camera_angle_x"] == pytest.approx(0.6911, abs=1e-4)
        assert len(meta["frames"]) == count
        for i, frame in enumerate(meta["frames"]):
            assert set(frame) == {"file_path", "rotation", "transform_matrix"}
            assert frame["file_path"] == f"./{split}/r_{i}"
            assert np.array(frame["transform_matrix"]).shape == (4, 4)
            image = iio.imread(written / (frame["file_path"] + ".png"))
            assert image.shape == (SIZE, SIZE, 4)
            assert image.dtype == np.uint8
            transparent = image[..., 3] == 0
            assert transparent.any() and (~transparent).any()
            assert np.all(image[transparent][:, :3] == 0)


def test_same_seed_gives_identical_bytes(written: pathlib.Path, tmp_path: pathlib.Path) -> None:
    again = _write(tmp_path / "again")
    files = sorted(p.relative_to(written) for p in written.rglob("*") if p.is_file())
    assert len(files) == 3 + sum(COUNTS.values())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for rel in files:
        assert (written / rel).read_bytes() == (again / rel).read_bytes(), rel


def test_seed_changes_only_train_poses(written: pathlib.Path, tmp_path: pathlib.Path) -> None:
    other = _write(tmp_path / "seed1", seed=1)
    assert not np.allclose(_load_poses(written, "train"), _load_poses(other, "train"))
    for split in ("val", "test"):
        np.testing.assert_array_equal(_load_poses(written, split), _load_poses(other, split))


def test_poses_are_proper_and_look_at_origin(written: pathlib.Path) -> None:
    positions = {}
    for split in COUNTS:
        poses = _load_poses(written, split)
        np.testing.assert_array_equal(poses[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (len(poses), 1)))
        for pose in poses:
            rot, pos = pose[:3, :3], pose[:3, 3]
            np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-9)
            assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-9)
            assert np.linalg.norm(pos) == pytest.approx(4.0, abs=1e-9)
            forward = -rot[:, 2]
            np.testing.assert_allclose(forward, -pos / np.linalg.norm(pos), atol=1e-9)
            # Blender convention: camera x axis stays horizontal, camera y axis points upwards.
            assert abs(rot[2, 0]) < 1e-9 and rot[2, 1] > 0.0
        elevations = np.degrees(np.arcsin(poses[:, 2, 3] / 4.0))
        positions[split] = poses[:, :3, 3]
        if split == "train":
            assert np.all((elevations >= 10.0 - 1e-9) & (elevations <= 60.0 + 1e-9))
        else:
            np.testing.assert_allclose(elevations, 30.0, atol=1e-9)
            azimuths = np.sort(np.arctan2(poses[:, 1, 3], poses[:, 0, 3]) % (2 * np.pi))
            steps = np.diff(np.append(azimuths, azimuths[0] + 2 * np.pi))
            np.testing.assert_allclose(steps, 2 * np.pi / len(poses), atol=1e-9)
    gaps = np.linalg.norm(positions["val"][:, None] - positions["test"][None], axis=-1)
    assert gaps.min() > 0.1


def test_centre_ray_hits_and_corners_are_background(written: pathlib.Path) -> None:
    # With an odd size the middle pixel's centre ray is the optical axis, through the origin,
    # which lies inside the big sphere.
    size = 15
    focal = builtin.focal_from_image_size(size)
    poses = [p for split in COUNTS for p in _load_poses(written, split)]
    poses.append(builtin.orbit_pose(1.0, np.deg2rad(45.0), radius=8.0))
    for pose in poses:
        image = ray_tracer.render_scene_image(pose, size, size, focal)
        assert image.shape == (size, size, 4) and image.dtype == np.float32
        assert image[size // 2, size // 2, 3] == 1.0
        assert np.all(image[[0, 0, -1, -1], [0, -1, 0, -1], 3] == 0.0)
        assert np.all(image[[0, 0, -1, -1], [0, -1, 0, -1], :3] == 0.0)


def test_supersampling_gives_fractional_edge_alpha() -> None:
    pose = builtin.orbit_pose(0.3, np.deg2rad(30.0))
    focal = builtin.focal_from_image_size(24)
    hard = ray_tracer.render_scene_image(pose, 24, 24, focal, supersample=1)[..., 3]
    soft = ray_tracer.render_scene_image(pose, 24, 24, focal, supersample=3)[..., 3]
    assert set(np.unique(hard)) == {0.0, 1.0}
    assert np.any((soft > 0.0) & (soft < 1.0))
    assert np.all((soft >= 0.0) & (soft <= 1.0))
    # Coverage converges: supersampled alpha stays close to the hard mask on average.
    assert abs(soft.mean() - hard.mean()) < 0.05


def test_image_axes_follow_opengl_convention() -> None:
    # Camera on +x looking at the origin: image right is world +y and image up is world +z.
    pose = builtin.look_at(np.array([4.0, 0.0, 0.0]))
    np.testing.assert_allclose(pose[:3, :3], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12)
    image = ray_tracer.render_scene_image(pose, 48, 48, builtin.focal_from_image_size(48))
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    covered = image[..., 3] > 0.5
    blue = covered & (b > r + 0.3) & (b > g + 0.3)  # sphere at world y = +0.5
    magenta = covered & (r > g + 0.3) & (b > g + 0.3)  # sphere at y = -0.45, the highest object
    assert blue.sum() > 10 and magenta.sum() > 10
    cols = np.arange(48)[None, :]
    rows = np.arange(48)[:, None]
    assert np.mean(np.broadcast_to(cols, blue.shape)[blue]) > 28
    assert np.mean(np.broadcast_to(cols, magenta.shape)[magenta]) < 20
    magenta_row = np.broadcast_to(rows, magenta.shape)[magenta].mean()
    assert magenta_row < np.broadcast_to(rows, covered.shape)[covered].mean() - 5


def _magenta_sphere() -> ray_tracer.Sphere:
    spheres = [
        o for o in ray_tracer.SCENE_OBJECTS if isinstance(o, ray_tracer.Sphere) and o.color2 is None
    ]
    return max(spheres, key=lambda s: s.center[2])


@pytest.mark.parametrize("tilt", [(0.0, 0.0, 0.0), (0.5, -0.5, -0.2), (0.3, -0.8, -0.6)])
def test_single_pixel_view_of_sphere_matches_closed_form(tilt: tuple[float, float, float]) -> None:
    sphere = _magenta_sphere()
    light = np.asarray(ray_tracer.LIGHT_DIR)
    normal = light + np.asarray(tilt)
    normal /= np.linalg.norm(normal)
    center = np.asarray(sphere.center)
    pose = builtin.look_at(center + 2.5 * normal, center)
    pixel = ray_tracer.render_scene_image(pose, 1, 1, focal=1.0, supersample=1)[0, 0]
    # The ray runs along the normal line, so it hits at centre + r * n and V = n there.
    n_dot_l = float(normal @ light)
    assert n_dot_l > 0.0
    half = (light + normal) / np.linalg.norm(light + normal)
    expected = np.asarray(sphere.color) * (ray_tracer.AMBIENT + ray_tracer.DIFFUSE * n_dot_l)
    expected = np.clip(
        expected + ray_tracer.SPECULAR * float(normal @ half) ** ray_tracer.SHININESS,
        0,
        1,
    )
    assert pixel[3] == 1.0
    np.testing.assert_allclose(pixel[:3], expected, atol=1e-5)


def test_shadowed_and_lit_floor_points_match_closed_form(monkeypatch: pytest.MonkeyPatch) -> None:
    light = np.asarray(ray_tracer.LIGHT_DIR)
    floor = ray_tracer.Box(lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 0.0), color=(0.5, 0.6, 0.7))
    blocker = ray_tracer.Sphere(center=tuple(0.6 * light), radius=0.2, color=(1.0, 0.0, 0.0))
    monkeypatch.setattr(ray_tracer, "SCENE_OBJECTS", (floor, blocker))
    view = np.array([-0.3, 0.3, 1.0]) / np.linalg.norm([-0.3, 0.3, 1.0])
    albedo = np.asarray(floor.color)

    def pixel_at(point: np.ndarray) -> np.ndarray:
        pose = builtin.look_at(point + 2.0 * view, point)
        return ray_tracer.render_scene_image(pose, 1, 1, focal=1.0, supersample=1)[0, 0]

    # The origin lies on the floor straight "below" the blocker as seen from the light.
    shadowed = pixel_at(np.zeros(3))
    np.testing.assert_allclose(shadowed, [*(albedo * ray_tracer.AMBIENT), 1.0], atol=1e-5)
    lit = pixel_at(np.array([-0.6, 0.6, 0.0]))
    half = (light + view) / np.linalg.norm(light + view)
    expected = albedo * (ray_tracer.AMBIENT + ray_tracer.DIFFUSE * light[2])
    expected += ray_tracer.SPECULAR * half[2] ** ray_tracer.SHININESS
    np.testing.assert_allclose(lit, [*np.clip(expected, 0, 1), 1.0], atol=1e-5)


def test_supersampling_averages_premultiplied_sub_rays() -> None:
    # The s = 2 sub-pixel rays of an [H, W] image are exactly the pixel-centre rays of a
    # [2H, 2W] image with twice the focal length.
    pose = builtin.orbit_pose(2.0, np.deg2rad(20.0))
    focal = builtin.focal_from_image_size(12)
    low = ray_tracer.render_scene_image(pose, 12, 12, focal, supersample=2).astype(np.float64)
    high = ray_tracer.render_scene_image(pose, 24, 24, 2 * focal, supersample=1).astype(np.float64)
    blocks = high.reshape(12, 2, 12, 2, 4)
    alpha = blocks[..., 3].mean(axis=(1, 3))
    premult = (blocks[..., :3] * blocks[..., 3:]).mean(axis=(1, 3))
    np.testing.assert_allclose(low[..., 3], alpha, atol=1e-6)
    np.testing.assert_allclose(low[..., :3] * low[..., 3:], premult, atol=1e-5)
    edge = (alpha > 0) & (alpha < 1)
    assert edge.any()
    # Straight alpha: edge colours are not darkened by the coverage.
    np.testing.assert_allclose(low[edge][:, :3], premult[edge] / alpha[edge][:, None], atol=1e-5)


def test_sphere_and_box_intersections_match_closed_form() -> None:
    origins = np.array([[0.0, 0.0, 5.0], [0.0, 0.6, 5.0], [0.0, 1.5, 5.0], [0.0, 0.0, 0.0]])
    dirs = np.tile([0.0, 0.0, -1.0], (4, 1))
    t = ray_tracer.intersect_sphere(origins, dirs, np.zeros(3), 1.0)
    np.testing.assert_allclose(t[:2], [4.0, 5.0 - np.sqrt(1.0 - 0.36)])
    assert t[2] == np.inf
    assert t[3] == pytest.approx(1.0)  # from inside: the exit point

    lo, hi = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 0.5])
    t = ray_tracer.intersect_box(origins, dirs, lo, hi)
    np.testing.assert_allclose(t[[0, 1, 3]], [4.5, 4.5, 1.0])
    assert t[2] == np.inf
    slanted = np.array([[3.0, 0.2, 0.0]]), np.array([[-1.0, 0.0, 0.0]])
    assert ray_tracer.intersect_box(*slanted, lo, hi)[0] == pytest.approx(2.0)
    points = np.array([[0.0, 0.0, 0.5], [1.0, 0.3, 0.0], [0.2, -1.0, 0.1], [0.0, 0.0, -1.0]])
    np.testing.assert_allclose(
        ray_tracer.box_normals(points, lo, hi),
        [[0, 0, 1], [1, 0, 0], [0, -1, 0], [0, 0, -1]],
    )


def test_scene_fits_blender_bounds() -> None:
    for obj in ray_tracer.SCENE_OBJECTS:
        if isinstance(obj, ray_tracer.Sphere):
            reach = np.linalg.norm(obj.center) + obj.radius
        else:
            corners = np.array(np.meshgrid(*zip(obj.lo, obj.hi, strict=True))).reshape(3, -1).T
            reach = np.linalg.norm(corners, axis=-1).max()
        assert reach < 1.3


def test_builtin_scene_dir_caches_atomically(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = []
    original = builtin.write_builtin_scene

    def counting(out_dir, **kwargs):
        # Until the write finishes, nothing may exist under the final name.
        assert not any(p.name.startswith("builtin_") for p in root.iterdir())
        out = original(out_dir, **kwargs)
        calls.append(out.stat().st_ino)
        return out

    monkeypatch.setattr(builtin, "write_builtin_scene", counting)
    root = tmp_path / "cache"
    first = builtin.builtin_scene_dir(seed=3, image_size=8, cache_root=str(root))
    assert first.parent == root and first.is_dir()
    for part in (builtin.DEFAULT_SCENE_VERSION, "3", "8"):
        assert part in first.name
    assert list(root.iterdir()) == [first]
    # The folder written is the one moved into place (an atomic rename, not a copy).
    assert first.stat().st_ino == calls[0]
    meta = json.loads((first / "transforms_train.json").read_text())
    assert len(meta["frames"]) == 100
    val, test = _load_poses(first, "val")[:, :3, 3], _load_poses(first, "test")[:, :3, 3]
    assert (len(val), len(test)) == (8, 16)
    assert np.linalg.norm(val[:, None] - test[None], axis=-1).min() > 0.1
    assert iio.imread(first / "test" / "r_15.png").shape == (8, 8, 4)
    mtimes = {p: p.stat().st_mtime_ns for p in first.rglob("*")}

    second = builtin.builtin_scene_dir(seed=3, image_size=8, cache_root=str(root))
    assert second == first and len(calls) == 1
    assert {p: p.stat().st_mtime_ns for p in first.rglob("*")} == mtimes

    monkeypatch.setenv("JAXNERF_CACHE", str(root))
    assert builtin.builtin_scene_dir(seed=3, image_size=8) == first
    assert len(calls) == 1


def test_builtin_scene_dir_failure_leaves_nothing(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def failing(out_dir, **kwargs):
        pathlib.Path(out_dir, "train").mkdir(parents=True)
        raise KeyboardInterrupt

    monkeypatch.setattr(builtin, "write_builtin_scene", failing)
    root = tmp_path / "cache"
    with pytest.raises(KeyboardInterrupt):
        builtin.builtin_scene_dir(seed=0, image_size=8, cache_root=str(root))
    assert list(root.iterdir()) == []


def test_builtin_scene_dir_race_loser_uses_winner(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "cache"
    winner = root / f"builtin_{builtin.DEFAULT_SCENE_VERSION}_seed0_size8"

    def racing(out_dir, **kwargs):
        # Another process finishes first while this one is still writing.
        for path in (winner, pathlib.Path(out_dir)):
            path.mkdir(parents=True)
            (path / "marker").write_text(str(path))

    monkeypatch.setattr(builtin, "write_builtin_scene", racing)
    got = builtin.builtin_scene_dir(seed=0, image_size=8, cache_root=str(root))
    assert got == winner
    assert (winner / "marker").read_text() == str(winner)
    assert list(root.iterdir()) == [winner]


def test_deepvoxels_layout_holds_opencv_poses_intrinsics_and_rgb_on_white(
    written: pathlib.Path, tmp_path: pathlib.Path
) -> None:
    counts = {"num_train": COUNTS["train"], "num_val": COUNTS["val"], "num_test": COUNTS["test"]}
    out = builtin.write_deepvoxels_scene(tmp_path / "dv", image_size=SIZE, **counts)
    focal = builtin.focal_from_image_size(SIZE)
    for split, folder in (("train", "train"), ("val", "validation"), ("test", "test")):
        lines = (out / folder / "intrinsics.txt").read_text().splitlines()
        assert [float(v) for v in lines[0].split()] == [focal, SIZE / 2, SIZE / 2, 0.0]
        assert lines[4].split() == [str(SIZE), str(SIZE)] and len(lines) == 5
        names = sorted(p.name for p in (out / folder / "pose").iterdir())
        assert names == [f"{i:06d}.txt" for i in range(COUNTS[split])]
        for i, blender_pose in enumerate(_load_poses(written, split)):
            pose = np.loadtxt(out / folder / "pose" / f"{i:06d}.txt")
            position = pose[:3, 3]
            np.testing.assert_array_equal(position, blender_pose[:3, 3])
            # OpenCV axes: +z forward (at the origin), +y down, +x as Blender's.
            np.testing.assert_allclose(pose[:3, 2], -position / np.linalg.norm(position), atol=1e-9)
            assert pose[2, 1] < 0.0
            np.testing.assert_array_equal(pose[:3, 0], blender_pose[:3, 0])
            rgb = iio.imread(out / folder / "rgb" / f"{i:06d}.png")
            rgba = iio.imread(written / split / f"r_{i}.png").astype(np.float64) / 255.0
            expected = rgba[..., :3] * rgba[..., 3:] + 1.0 - rgba[..., 3:]
            assert rgb.shape == (SIZE, SIZE, 3) and rgb.dtype == np.uint8
            np.testing.assert_allclose(rgb / 255.0, expected, atol=0.5 / 255 + 1e-9)
            assert np.all(rgb[0, 0] == 255)  # A background corner: white.


def test_the_backdrop_fills_every_missed_ray_and_leaves_the_objects(tmp_path) -> None:
    """The scene with a background: opaque everywhere, the objects' pixels those of the
    textured objects alone, and the backdrop met on the sphere of its radius."""
    pose = builtin.orbit_pose(0.7, np.deg2rad(20))
    focal = builtin.focal_from_image_size(24)
    alone = ray_tracer.render_scene_image(pose, 24, 24, focal, supersample=1, textured=True)
    inside = ray_tracer.render_scene_image(
        pose, 24, 24, focal, supersample=1, textured=True, backdrop=True
    )
    assert np.all(inside[..., 3] == 1.0)
    hit = alone[..., 3] == 1.0
    assert 0 < hit.sum() < hit.size  # The view holds both objects and background.
    np.testing.assert_array_equal(inside[hit, :3], alone[hit, :3])
    # Closed form: from the origin every direction meets the sphere at its radius, so
    # the colour of direction d is the texture at radius * d.
    directions = ray_tracer._unit((0.3, -0.2, 0.9)), ray_tracer._unit((-1.0, 0.1, -0.1))
    directions = np.asarray(directions)
    colors = ray_tracer.backdrop_color(np.zeros((2, 3)), directions)
    offset = ray_tracer.backdrop_color(0.5 * directions, directions)  # Nearer, same point.
    np.testing.assert_allclose(colors, offset, atol=1e-12)
    far_away = ray_tracer.backdrop_color(np.zeros((2, 3)), -directions)
    assert not np.allclose(colors, far_away)
    scene = builtin.write_builtin_scene(tmp_path / "s", image_size=16, num_train=2, num_val=1,
                                        num_test=1, backdrop=True)  # fmt: skip
    image = iio.imread(scene / "train" / "r_0.png")
    assert image.shape == (16, 16, 4) and np.all(image[..., 3] == 255)


@pytest.mark.slow
def test_the_backdrop_scene_app_writes_an_opaque_scene_and_refuses_a_full_folder(tmp_path):
    import subprocess
    import sys

    repo = pathlib.Path(__file__).parents[1]

    def run(*args):
        command = [sys.executable, "-m", "experiments.backdrop_scene", *args]
        return subprocess.run(command, capture_output=True, text=True, cwd=repo)

    done = run(f"--out={tmp_path / 'b'}", "--size=8")
    assert done.returncode == 0, done.stderr
    assert "unbounded_cpu.flags" in done.stdout
    image = iio.imread(tmp_path / "b" / "test" / "r_0.png")
    assert image.shape == (8, 8, 4) and np.all(image[..., 3] == 255)
    again = run(f"--out={tmp_path / 'b'}")
    assert again.returncode == 2 and "is not empty" in again.stderr
    assert "Traceback" not in again.stderr
