"""The live viewer: viser's cameras as ours, a viewer frame of a training camera is
render_image of its rays, a real browser (headless Chromium) shows the render, beside
training too, and a taken port or a run without checkpoints is refused."""

import base64
import dataclasses
import json
import os
import pathlib
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.request

import imageio.v3 as iio
import numpy as np
import pytest

from jaxnerf.config import Config
from jaxnerf.errors import ConfigError
from jaxnerf.export.images import depth_colors, to_uint8
from jaxnerf.nerf import model
from jaxnerf.scenes import camera_poses, datasets
from jaxnerf.viewer import browser_camera

viser = pytest.importorskip("viser")
tf = viser.transforms
from jaxnerf import view  # noqa: E402 (needs viser)
from jaxnerf.viewer import frames, live_view, serving  # noqa: E402

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    # WebGL on the CPU (SwiftShader): Chromium only falls back to it when allowed.
    "--enable-unsafe-swiftshader",
]  # fmt: skip


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _viser_pose(camera: browser_camera.ViewCamera) -> np.ndarray:
    """A viewer camera's OpenGL camera-to-world by viser's own rotation code and its
    documented axes (OpenCV: +z looks, -y is up), not ours."""
    pose = np.eye(4)
    rotation = tf.SO3(np.asarray(camera.wxyz)).as_matrix()
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = rotation[:, 0], -rotation[:, 1], -rotation[:, 2]
    pose[:3, 3] = camera.position
    return pose


def _expected_render(cfg, state, camera, rows, chunk, mesh):
    """render_image of the viewer camera's rays, made by the dataset's ray code."""
    height, width = rows, round(rows * camera.aspect)
    focal = 0.5 * height / np.tan(0.5 * camera.fov)
    rays = datasets.camera_rays(height, width, focal, _viser_pose(camera).astype(np.float32), cfg)
    return model.render_image(state.model, rays, cfg, chunk, mesh)


def test_quaternions_and_axes_follow_viser():
    rng = np.random.default_rng(0)
    half_turns = [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    for wxyz in [*rng.normal(size=(20, 4)), [1.0, 0.0, 0.0, 0.0], *half_turns]:
        wxyz = np.asarray(wxyz) / np.linalg.norm(wxyz)
        rotation = tf.SO3(wxyz).as_matrix()
        ours = browser_camera.rotation_from_quaternion(wxyz)
        np.testing.assert_allclose(ours, rotation, atol=1e-12)
        back = browser_camera.quaternion_from_rotation(rotation)
        assert np.allclose(back, wxyz, atol=1e-9) or np.allclose(back, -wxyz, atol=1e-9)
    # A camera at (3, -2, 1.5) looking at the origin, z up (our axes: it looks down -z).
    pose = camera_poses.look_frame(np.array([3.0, -2.0, 1.5]), np.array([0.0, 0.0, 1.0]),
                               np.array([3.0, -2.0, 1.5]))  # fmt: skip
    camera = browser_camera.view_camera(pose, fov=0.7, aspect=1.5)
    np.testing.assert_allclose(_viser_pose(camera), pose, atol=1e-12)
    np.testing.assert_allclose(browser_camera.camera_to_world(camera), pose, atol=1e-12)
    looking = tf.SO3(camera.wxyz).as_matrix()[:, 2]
    np.testing.assert_allclose(looking, -pose[:3, 3] / np.linalg.norm(pose[:3, 3]), atol=1e-12)


@pytest.mark.parametrize("dataset", ["blender", "llff"])
def test_frame_rays_of_a_training_camera_are_its_dataset_rays(dataset):
    cfg = Config(dataset=dataset)  # LLFF: NDC rays.
    assert cfg.use_ndc == (dataset == "llff")
    height, width, focal = 16, 16, 20.0  # The tiny run's image size: its ops are compiled.
    pose = np.eye(4, dtype=np.float32)
    pose[:3, :3] = tf.SO3.from_rpy_radians(0.1, -0.2, 0.3).as_matrix()
    pose[:3, 3] = [0.1, -0.2, 0.3]
    training = browser_camera.Intrinsics(height, width, focal)
    fov = browser_camera.fov_from_focal(focal, height)
    camera = browser_camera.view_camera(pose, fov, width / height)
    want = datasets.camera_rays(height, width, focal, pose, cfg)
    got_rays = browser_camera.frame_rays(camera, height, cfg, training)
    for got, expected in zip(got_rays, want, strict=True):
        np.testing.assert_allclose(got, expected, atol=2e-5)
    # A canvas twice as wide at the same field of view holds the training image in its
    # middle columns: the NDC warp is the training cameras', not the canvas's.
    wide = browser_camera.view_camera(pose, fov, 2 * width / height)
    rays = browser_camera.frame_rays(wide, height, cfg, training)
    for got, expected in zip(rays, want, strict=True):
        np.testing.assert_allclose(got[:, width // 2 : width // 2 + width], expected, atol=2e-5)


@pytest.fixture(scope="module")
def run_viewer(tiny_run, tmp_path_factory):
    """A viewer of the tiny run (not started), with its parameters."""
    cfg, state = tiny_run
    split = datasets.load_split(cfg, "train")
    out_dir = tmp_path_factory.mktemp("view")
    # Full frames of the training images' 16 rows: with a square canvas, the shapes
    # that the rest of the module compiles.
    live = live_view.Viewer(cfg, split, "127.0.0.1", 0, out_dir=out_dir, rows=split.height)
    live.set_model(2, state.model)
    return live


def test_a_viewer_frame_of_a_training_camera_is_render_image_of_its_rays(tiny_run, run_viewer):
    cfg, state = tiny_run
    split = run_viewer.split
    pose = split.camera_to_worlds[1]
    # The camera as viser would send it, by viser's own conversion.
    rotation = pose[:3, :3].astype(np.float64) @ np.diag([1.0, -1.0, -1.0])
    camera = browser_camera.ViewCamera(
        pose[:3, 3].astype(np.float64), tf.SO3.from_matrix(rotation).wxyz,
        browser_camera.fov_from_focal(split.focal, split.height), split.width / split.height,
    )  # fmt: skip
    got = frames.render_frame(
        run_viewer.snapshot, camera, split.height, cfg, run_viewer.intrinsics,
        run_viewer.chunk, run_viewer.mesh, still_wanted=lambda: True,
    )  # fmt: skip
    rays = datasets.camera_rays(split.height, split.width, split.focal, pose, cfg)
    want = model.render_image(state.model, rays, cfg, run_viewer.chunk, run_viewer.mesh)
    for key in ("rgb", "depth", "acc"):
        np.testing.assert_allclose(got[key], want[key], atol=1e-5)
    rgb = to_uint8(want["rgb"]).astype(int)
    assert np.abs(frames.frame_image(got, "RGB", cfg) - rgb).max() <= 1
    depth = to_uint8(depth_colors(want["depth"], want["acc"], cfg.near, cfg.far))
    assert np.abs(frames.frame_image(got, "Depth", cfg) - depth.astype(int)).max() <= 1
    opacity = frames.frame_image(got, "Opacity", cfg)
    assert np.abs(opacity[..., 1] - to_uint8(want["acc"]).astype(int)).max() <= 1
    # Abandoned between bands once the camera is no longer wanted.
    assert frames.render_frame(
        run_viewer.snapshot, camera, split.height, cfg, run_viewer.intrinsics,
        run_viewer.chunk, run_viewer.mesh, still_wanted=lambda: False,
    ) is None  # fmt: skip


class _Chromium:
    """Headless Chromium driven over the DevTools protocol (a websocket), its viewport
    width x height CSS pixels, one device pixel each."""

    def __init__(self, width: int, height: int):
        from websockets.sync.client import connect

        self.profile = tempfile.mkdtemp(prefix="jaxnerf-chromium-")
        self.process = subprocess.Popen(
            [_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}",
             "--remote-debugging-port=0", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        port_file = pathlib.Path(self.profile) / "DevToolsActivePort"
        deadline = time.monotonic() + 30
        while not (port_file.is_file() and len(port_file.read_text().split()) >= 2):
            assert time.monotonic() < deadline and self.process.poll() is None, "no Chromium"
            time.sleep(0.05)
        devtools = f"http://127.0.0.1:{port_file.read_text().split()[0]}"
        pages = json.load(urllib.request.urlopen(f"{devtools}/json", timeout=10))
        page = next(p for p in pages if p["type"] == "page")
        self.socket = connect(page["webSocketDebuggerUrl"], max_size=None)
        self.calls = 0
        self.call(
            "Emulation.setDeviceMetricsOverride", width=width, height=height,
            deviceScaleFactor=1, mobile=False,
        )  # fmt: skip

    def call(self, method: str, **params) -> dict:
        self.calls += 1
        self.socket.send(json.dumps({"id": self.calls, "method": method, "params": params}))
        while True:
            reply = json.loads(self.socket.recv(timeout=30))
            if reply.get("id") == self.calls:
                return reply["result"]

    def open(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str):
        reply = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return reply["result"].get("value")

    def canvas(self) -> list[float]:
        """[x, y, width, height] of the page's 3D canvas."""
        return json.loads(self.evaluate(
            "JSON.stringify((r => [r.x, r.y, r.width, r.height])"
            "(document.querySelector('canvas').getBoundingClientRect()))"
        ))  # fmt: skip

    def screenshot(self) -> np.ndarray:
        reply = self.call("Page.captureScreenshot", format="png", optimizeForSpeed=True)
        return iio.imread(base64.b64decode(reply["data"]))[..., :3]

    def close(self) -> None:
        self.socket.close()
        self.process.terminate()
        self.process.wait(timeout=10)
        shutil.rmtree(self.profile, ignore_errors=True)


def _chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        message = "no chromium on PATH (Debian: apt-get install chromium)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return found


@pytest.fixture(scope="module")
def browser():
    # The side panel docks right of the canvas, 320 pixels wide: a square canvas, small
    # for quick screenshots (software WebGL).
    chromium = _Chromium(640, 320)
    yield chromium
    chromium.close()


def _leave(browser: _Chromium, live: live_view.Viewer) -> None:
    """Closes the page, then the viewer: without a tab, the server stops at once."""
    browser.open("about:blank")
    deadline = time.monotonic() + 5
    while live.tabs and time.monotonic() < deadline:
        time.sleep(0.02)
    live.close()


def _canvas_samples(shot: np.ndarray, canvas: list, height: int, width: int) -> np.ndarray:
    """The screenshot at the centres of a height x width frame stretched over the canvas."""
    x, y, w, h = canvas
    rows = (y + (np.arange(height) + 0.5) * h / height).astype(int)
    cols = (x + (np.arange(width) + 0.5) * w / width).astype(int)
    return shot[rows[:, None], cols[None, :]] / 255.0


def _wait_for_frame(live: live_view.Viewer, wanted, timeout: float):
    """The newest (client id, Frame) of those the viewer has sent for which wanted(frame)
    holds, waiting up to timeout seconds for one."""
    deadline = time.monotonic() + timeout
    while True:
        found = [item for item in live.frames() if wanted(item[1])]
        if found:
            return found[-1]
        if time.monotonic() > deadline:
            raise TimeoutError(f"no such frame sent within {timeout} s")
        time.sleep(0.05)


def _at_camera(pose: np.ndarray, full: bool):
    def wanted(frame) -> bool:
        return frame.full == full and np.allclose(_viser_pose(frame.camera), pose, atol=1e-4)

    return wanted


def _check_the_page_shows(browser: _Chromium, want: np.ndarray) -> np.ndarray:
    """Screenshots until the canvas shows want ([H, W, 3] in [0, 1]), stretched over
    it, within JPEG's and filtering's error; returns the canvas's samples."""
    canvas = browser.canvas()
    height, width = want.shape[:2]
    _hide_notifications(browser)
    assert abs(canvas[2] / canvas[3] - width / height) < 0.05
    # Until the page settles: a screenshot can catch a frame that is still changing.
    deadline, error, shift = time.monotonic() + 20, np.inf, np.full(3, np.inf)
    while time.monotonic() < deadline:
        shot = _canvas_samples(browser.screenshot(), canvas, height, width)
        error = np.median(np.abs(shot - want))
        shift = np.median((shot - want).reshape(-1, 3), axis=0)
        if error < 0.03 and np.abs(shift).max() < 0.02:
            break
        time.sleep(0.3)
    assert error < 0.03, error
    assert np.abs(shift).max() < 0.02, shift  # No colour is off.
    # Pixel by pixel, against the JPEG the viewer sends (encoded as viser encodes it
    # without OpenCV): its chroma, kept at half resolution, is off by more than 0.06
    # in a fifth of a 16-pixel frame's pixels.
    sent = iio.imwrite("<bytes>", to_uint8(want), extension=".jpeg", quality=live_view.JPEG_QUALITY)
    shown = iio.imread(sent) / 255.0
    assert np.mean(np.abs(shot - shown).max(-1) < 0.06) > 0.9
    return shot


def _hide_notifications(browser: _Chromium) -> None:
    """Hides viser's notices over the canvas (headless Chromium's "software WebGL")."""
    browser.evaluate(
        "document.querySelectorAll('.mantine-Notification-root')"
        ".forEach(n => n.style.display = 'none')"
    )


@pytest.mark.slow
def test_the_browser_shows_the_render_of_its_camera(tiny_run, run_viewer, browser):
    cfg, state = tiny_run
    live = run_viewer.start()
    try:
        browser.open(live.url)
        # The page opens at the first training camera (its very first camera message
        # may be three.js's default): three.js's own quaternion of that pose.
        pose = live.split.camera_to_worlds[0]
        client, frame = _wait_for_frame(live, _at_camera(pose, full=True), timeout=60)
        want = _expected_render(cfg, state, frame.camera, frame.rows, live.chunk, live.mesh)
        assert np.abs(frame.image - to_uint8(want["rgb"]).astype(int)).max() <= 1
        # Not the page's white: the render (far from white).
        assert np.abs(np.median(want["rgb"].reshape(-1, 3), axis=0) - 1.0).max() > 0.2
        _check_the_page_shows(browser, want["rgb"])
        # The panel's button writes the full frame.
        browser.evaluate(
            "[...document.querySelectorAll('button')]"
            ".find(b => b.textContent.includes('Save PNG')).click()"
        )
        saved = live.out_dir / "frame_0000.png"
        deadline = time.monotonic() + 20
        while not saved.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.2)
        assert np.array_equal(iio.imread(saved), frame.image)
        # Clicking a frustum moves the page's camera to its training camera.
        target = live.split.camera_to_worlds[2]
        camera = browser_camera.view_camera(target, frame.camera.fov, frame.camera.aspect)
        live.move_camera(live.server.get_clients()[client], camera)
        _wait_for_frame(live, _at_camera(target, full=True), timeout=30)
    finally:
        _leave(browser, live)


@pytest.mark.slow
def test_beside_training_the_browser_gets_the_offered_parameters(tiny_run, browser):
    cfg, state = tiny_run
    split = datasets.load_split(cfg, "train")
    # Frames of a quarter of 64 rows: the 16 rows of the module's compiled shapes.
    live = live_view.Viewer(cfg, split, "127.0.0.1", 0, training=True, rows=64).start()
    try:
        live.offer(5, state)
        assert live.step is None  # No tab: nothing copied, nothing rendered.
        browser.open(live.url)
        deadline = time.monotonic() + 60
        while live.step is None:  # As the training loop offers each step's state.
            assert time.monotonic() < deadline, "the page never connected"
            live.offer(5, state)
            time.sleep(0.05)
        live.offer(6, state)
        assert live.step == 5  # Copied once per frame, and the next is not due yet.
        pose = split.camera_to_worlds[0]
        _, frame = _wait_for_frame(live, _at_camera(pose, full=False), timeout=60)
        assert live.step == 5 and frame.rows == live.settings.rows // live_view.PREVIEW_DIVISOR
        want = _expected_render(cfg, state, frame.camera, frame.rows, live.chunk, live.mesh)
        assert np.abs(frame.image - to_uint8(want["rgb"]).astype(int)).max() <= 1
        _check_the_page_shows(browser, want["rgb"])
        assert "Step 5 (training)" in browser.evaluate("document.body.innerText")
    finally:
        _leave(browser, live)


def test_train_with_viewer_serves_beside_the_run_and_closes(tiny_run, tmp_path, capsys):
    from jaxnerf import train as train_lib

    cfg, _ = tiny_run
    shutil.copytree(cfg.train_dir, tmp_path / "run")
    port = _free_port()
    resumed = dataclasses.replace(
        cfg, train_dir=str(tmp_path / "run"), viewer=True, viewer_port=port
    )
    state = train_lib.train(resumed, until_step=4)  # No config change: nothing trains else.
    assert int(state.step) == 4
    assert f"Viewer of the current parameters: http://127.0.0.1:{port}/" in capsys.readouterr().out
    serving.check_port_free("127.0.0.1", port)  # Closed with the run.
    saved = Config.load(tmp_path / "run" / "config.json")  # The command's, not the run's.
    assert not saved.viewer and saved.viewer_port == Config.viewer_port


def test_a_taken_port_and_a_run_without_checkpoints_are_refused(tiny_run, tmp_path, capsys):
    from jaxnerf.errors import run_main

    cfg, _ = tiny_run
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ConfigError, match=f"--viewer_port={port} is not free"):
            serving.check_port_free("127.0.0.1", port, "viewer_port")
        with pytest.raises(SystemExit) as stopped:
            run_main(lambda _: view.load_viewer(cfg.train_dir, "", "127.0.0.1", port), ["view"])
    assert stopped.value.code == 2
    error = capsys.readouterr().err
    assert f"--port={port} is not free on 127.0.0.1" in error
    assert "Pick another port with --port=<port>" in error
    with pytest.raises(ConfigError, match="--port=70000 is no port"):
        serving.check_port_free("127.0.0.1", 70000)
    (tmp_path / "config.json").write_text(json.dumps({"seed": 0}))
    with pytest.raises(ConfigError, match="no checkpoint"):
        view.load_viewer(str(tmp_path), "", "127.0.0.1", _free_port())


@pytest.mark.slow
@pytest.mark.skipif(
    not os.environ.get("JAXNERF_WRITE_DOCS"), reason="writes docs/viewer.png when asked"
)
def test_write_the_readme_screenshot(browser):
    """JAXNERF_WRITE_DOCS=1 JAXNERF_DOCS_RUN=<train_dir of a 360-degree scene>:
    docs/viewer.png from that run, its page checked like the tiny run's, then seen from
    beside and behind the first camera, with the training cameras."""
    run = os.environ.get("JAXNERF_DOCS_RUN", str(REPO_ROOT / "runs" / "demo"))
    live = view.load_viewer(run, "", "127.0.0.1", _free_port())
    live.settings = dataclasses.replace(live.settings, rows=256)
    live.start()
    try:
        browser.call(
            "Emulation.setDeviceMetricsOverride", width=1280, height=720,
            deviceScaleFactor=1, mobile=False,
        )  # fmt: skip
        browser.open(live.url)
        live.show_training_cameras(False)
        pose = live.split.camera_to_worlds[0]
        client, frame = _wait_for_frame(live, _at_camera(pose, full=True), timeout=300)
        config = live.render_config(live.settings)  # The occupancy sampler's box bounds.
        want = _expected_render(
            config, live.snapshot, frame.camera, frame.rows, live.chunk, live.mesh
        )
        _check_the_page_shows(browser, want["rgb"])
        # A little to the side and back: the nearest training cameras in view.
        up = browser_camera.scene_up(live.split.camera_to_worlds)
        turn = tf.SO3.exp(up * np.deg2rad(12.0)).as_matrix()
        position = 1.3 * turn @ pose[:3, 3].astype(np.float64)
        aside = camera_poses.look_frame(position, up, position)
        camera = browser_camera.view_camera(aside, frame.camera.fov, frame.camera.aspect)
        live.move_camera(live.server.get_clients()[client], camera)
        _wait_for_frame(live, _at_camera(aside, full=True), timeout=300)
        live.show_training_cameras(True)
        time.sleep(2.0)
        iio.imwrite(REPO_ROOT / "docs" / "viewer.png", browser.screenshot())
    finally:
        _leave(browser, live)
