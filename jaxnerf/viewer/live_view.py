"""The live viewer: a run's render in the browser, on viser (pip install -e '.[viewer]').

Served by `python -m jaxnerf.view` (a trained run) and by `jaxnerf.train --viewer`
(beside training). The browser orbits and flies its camera; every camera message is
turned into our rays (jaxnerf/viewer/browser_camera.py) and rendered by model.render_image in
one worker thread, which always takes the newest camera of each tab: a frame at
1/PREVIEW_DIVISOR of the chosen resolution while the camera moves, the full one once it
has rested (abandoned between row bands when the camera moves again): when each tab gets
which frame is jaxnerf/viewer/frame_schedule.py's.
The frame is the scene's background image, so viser's own drawings (the training
cameras, as frustums) appear in front of it, or behind it where the render's depth says so.

Beside training the viewer renders only the preview, only for a connected tab whose
camera or parameters changed, and paces itself so that rendering takes a small share of
the time (frame_schedule's pace). The training loop calls `offer` after each step; it
costs a clock read unless a tab is connected and a frame is due, when it copies the
parameters (and grid): the train step donates its state, so a bare reference would be
freed by the next step.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import pathlib
import threading
import time
from typing import Any, NamedTuple

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np

from jaxnerf import devices
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError
from jaxnerf.export.images import to_uint8
from jaxnerf.nerf import model
from jaxnerf.scenes import reading
from jaxnerf.viewer import browser_camera, sampler_controls
from jaxnerf.viewer.browser_camera import Intrinsics, ViewCamera
from jaxnerf.viewer.frame_schedule import FrameKind, FrameSchedule, TabView
from jaxnerf.viewer.frames import (
    MODES,
    Frame,
    Settings,
    Snapshot,
    composite_depth,
    frame_image,
    render_frame,
)
from jaxnerf.viewer.serving import check_port_free, require_viser

# Frames go to the browser as JPEGs of this quality.
JPEG_QUALITY = 90
# The moving camera's frames have this many times fewer rows (and columns).
PREVIEW_DIVISOR = 4
# Rays per render call when the run's --chunk is 0: one fixed size, so that frames of
# every size and aspect share one compiled renderer.
DEFAULT_CHUNK = 4096
# Training images drawn on their frustums: at most this many, this many pixels tall.
MAX_THUMBNAILS = 300
THUMBNAIL_ROWS = 48


@dataclasses.dataclass
class _Tab:
    """One connected browser tab: its newest camera and what it was last sent."""

    client: Any
    camera: ViewCamera | None = None
    version: int = 0  # Counts its camera messages.
    changed_at: float = 0.0  # When its camera, the settings or the model last changed.
    shown: tuple | None = None  # (camera version, settings, model version) of its frame.
    shown_full: bool = False
    # The training camera it sits at, hidden for it alone (a client-scoped node that
    # shadows the frustum): its image would cover the whole view.
    inside: int | None = None
    shadow: Any = None


class _Job(NamedTuple):
    tab: _Tab
    key: tuple  # Viewer._key of the tab when the job was made.
    camera: ViewCamera
    snapshot: Snapshot
    full: bool


class Viewer:
    """A viser server showing one run; `set_model` or `offer` gives it what to render.

    config: the run's config. split: its training images and cameras (for the
    frustums, the first view and the NDC intrinsics). training: serve beside training
    (preview frames only, throttled). out_dir: where Save PNG writes frame_XXXX.png.
    chunk: rays per render call (0: the run's --chunk, else DEFAULT_CHUNK).
    rows: the full frame's initial rows (0: the training images', within 128..512).
    """

    def __init__(
        self,
        config: Config,
        split: reading.SceneSplit,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        port_flag: str = "port",
        training: bool = False,
        out_dir: str | pathlib.Path | None = None,
        chunk: int = 0,
        rows: int = 0,
    ):
        self.config, self.split, self.host, self.port = config, split, host, port
        self.port_flag, self.training = port_flag, training
        self.out_dir = pathlib.Path(out_dir or pathlib.Path(config.train_dir) / "view")
        self.intrinsics = Intrinsics(split.height, split.width, float(split.focal))
        self.train_fov = browser_camera.fov_from_focal(split.focal, split.height)
        self.mesh = devices.device_mesh()
        chunk = chunk or config.chunk or DEFAULT_CHUNK
        self.chunk = -(-chunk // self.mesh.size) * self.mesh.size
        rows = rows or int(np.clip(split.height, 128, 512))
        self.settings = Settings(MODES[0], rows)
        self.server = None
        self.url = ""
        self._wake = threading.Condition()
        self._render_lock = threading.Lock()
        self._tabs: dict[int, _Tab] = {}
        self._snapshot: Snapshot | None = None
        self._model_version = 0
        # Which frame each tab gets when; beside training, whether the parameters were
        # copied since the last frame.
        self._schedule = FrameSchedule(training)
        self._want_params = True
        self._frames: list[tuple[int, Frame]] = []  # (client id, frame), newest last.
        self._stopping = False
        self._worker = threading.Thread(target=self._work, name="viewer-render", daemon=True)
        self._status = None
        self._frustums = []
        self._frustum_scale = browser_camera.frustum_scale(split.camera_to_worlds)
        self._shadow_lock = threading.Lock()

    # Serving.

    def start(self) -> Viewer:
        """Starts the server (checking the port first) and the render worker."""
        require_viser()
        import viser

        check_port_free(self.host, self.port, self.port_flag)
        # A browser's speculative connections that never speak HTTP are logged as
        # failed handshakes: noise for a viewer.
        logging.getLogger("websockets.server").setLevel(logging.CRITICAL)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: we print the URL.
            self.server = viser.ViserServer(host=self.host, port=self.port, verbose=False)
        if self.port and self.server.get_port() != self.port:
            # Taken between the check and the server's bind (viser then moves on).
            self.server.stop()
            check_port_free(self.host, self.port, self.port_flag)
        self.port = self.server.get_port()
        shown_host = "localhost" if self.host in ("", "0.0.0.0") else self.host
        self.url = f"http://{shown_host}:{self.port}/"
        self.server.gui.configure_theme(show_share_button=False)
        self.server.gui.main_panel.dock_right()  # Beside the render, not over it.
        self._add_scene()
        self._add_panel()
        self.server.on_client_connect(self._connected)
        self.server.on_client_disconnect(self._disconnected)
        self._worker.start()
        return self

    def close(self, wait: float = 2.0) -> None:
        """Stops the worker and the server. With a browser still connected, viser's
        shutdown can take seconds (the browser reconnects): after `wait` seconds it
        finishes in the background, and the port is freed when it has."""
        with self._wake:
            self._stopping = True
            self._wake.notify_all()
        if self._worker.is_alive():
            self._worker.join(timeout=30)
        if self.server is not None:
            stopping = threading.Thread(target=self.server.stop, name="viewer-stop", daemon=True)
            stopping.start()
            stopping.join(wait)

    def set_model(self, step: int, trained: model.TrainedModel) -> None:
        """What to render from now on (replicated onto the render devices once)."""
        trained = devices.replicate(trained, self.mesh)
        with self._wake:
            self._snapshot = Snapshot(int(step), trained)
            self._model_version += 1
            now = time.monotonic()
            for tab in self._tabs.values():
                tab.changed_at = now
            self._wake.notify_all()
        if self._status is not None:
            self._status.content = self._status_text()

    def _status_text(self) -> str:
        if self._snapshot is None:
            return "Waiting for the parameters..."
        what = "training" if self.training else "newest checkpoint"
        return f"**Step {self._snapshot.step}** ({what}) of `{self.config.train_dir}`"

    @property
    def tabs(self) -> int:
        """How many browser tabs are connected."""
        return len(self._tabs)

    @property
    def snapshot(self) -> Snapshot | None:
        """What the viewer renders now (None before set_model or offer)."""
        return self._snapshot

    @property
    def step(self) -> int | None:
        """The step of the parameters shown (None before any)."""
        snapshot = self._snapshot
        return None if snapshot is None else snapshot.step

    def offer(self, step: int, state) -> None:
        """The training loop's hook after each step: copies the state's parameters and
        grid for the viewer when a tab is connected and its next frame is due; otherwise
        does nothing."""
        if not (self._want_params and self._tabs) or time.monotonic() < (
            self._schedule.next_render_at
        ):
            return
        self._want_params = False
        self.set_model(step, jax.tree.map(jnp.copy, state.model))

    def frames(self) -> list[tuple[int, Frame]]:
        """The frames sent so far, oldest first, as (client id, Frame)."""
        with self._wake:
            return list(self._frames)

    # The scene and the side panel.

    def _add_scene(self) -> None:
        poses = self.split.camera_to_worlds
        scene = self.server.scene
        scene.set_up_direction(tuple(browser_camera.scene_up(poses)))
        first = poses[0].astype(np.float64)
        distance = browser_camera.orbit_distance(first, self.split.bounds)
        initial = self.server.initial_camera
        initial.fov = self.train_fov
        initial.position = tuple(first[:3, 3])
        initial.look_at = tuple(first[:3, 3] - distance * first[:3, 2])
        initial.up = tuple(first[:3, 1])
        aspect = self.split.width / self.split.height
        scale = self._frustum_scale
        thumbnails = len(poses) <= MAX_THUMBNAILS
        step = max(1, self.split.height // THUMBNAIL_ROWS)
        for i, pose in enumerate(poses):
            camera = browser_camera.view_camera(pose, self.train_fov, aspect)
            image = to_uint8(self.split.images[i, ::step, ::step]) if thumbnails else None
            frustum = scene.add_camera_frustum(
                f"/training_cameras/{i:03d}", fov=self.train_fov, aspect=aspect, scale=scale,
                thickness=1.5, thickness_units="screen", color=(200, 120, 20), image=image,
                format="jpeg",
                wxyz=camera.wxyz, position=camera.position,
            )  # fmt: skip
            frustum.on_click(lambda event, camera=camera: self.move_camera(event.client, camera))
            self._frustums.append(frustum)

    def move_camera(self, client, camera: ViewCamera) -> None:
        """Moves a tab's camera (viser's client handle) there: a frustum was clicked."""
        if client is None:
            return
        with client.atomic():
            client.camera.wxyz = camera.wxyz
            client.camera.position = camera.position
            client.camera.fov = camera.fov

    def _add_panel(self) -> None:
        gui = self.server.gui
        self._status = gui.add_markdown(self._status_text())
        mode = gui.add_dropdown("Output", MODES, initial_value=self.settings.mode)
        rows = gui.add_slider(
            "Resolution", min=16, max=1024, step=16, initial_value=self.settings.rows,
            hint="Rows of the full frame; a moving camera's frames have a quarter of them.",
        )  # fmt: skip
        mode.on_update(lambda _: self._change(mode=mode.value))
        rows.on_update(lambda _: self._change(rows=int(rows.value)))
        choices = sampler_controls.controls_for(self.config).render_time_fields(self.config)
        with gui.add_folder("Sampler"):
            for field, (label, values) in choices.items():
                trained = getattr(self.config, field)
                dropdown = gui.add_dropdown(
                    label, [str(v) for v in values], initial_value=str(trained),
                    hint=f"Trained with {trained}; another value compiles the renderer once.",
                )  # fmt: skip
                dropdown.on_update(
                    lambda event, field=field: self._change_sampler(field, int(event.target.value))
                )
        save = gui.add_button("Save PNG", hint=f"Writes the full frame to {self.out_dir}/")
        save.on_click(lambda event: self._save_png(event.client))
        cameras = gui.add_checkbox("Training cameras", True)
        cameras.on_update(lambda _: self.show_training_cameras(cameras.value))

    def show_training_cameras(self, visible: bool) -> None:
        """Shows or hides the frustums (for every tab; the panel's checkbox)."""
        for frustum in self._frustums:
            frustum.visible = visible

    def _change(self, **changes) -> None:
        with self._wake:
            self.settings = dataclasses.replace(self.settings, **changes)
            now = time.monotonic()
            for tab in self._tabs.values():
                tab.changed_at = now
            self._wake.notify_all()

    def _change_sampler(self, field: str, value: int) -> None:
        sampler = dict(self.settings.sampler)
        sampler[field] = value
        trained = getattr(self.config, field)
        self._change(sampler=tuple(sorted((k, v) for k, v in sampler.items() if v != trained)))

    def render_config(self, settings: Settings) -> Config:
        """The run's config with the panel's sampler overrides, as the sampler renders a
        free camera (sampler_controls: the occupancy sampler's steps outside NDC are
        bounded by the grid's box, not by --near and --far)."""
        config = dataclasses.replace(self.config, **dict(settings.sampler))
        config = sampler_controls.controls_for(config).view_config(config)
        return config.validate() if settings.sampler else config

    # Tabs and their cameras.

    def _connected(self, client) -> None:
        tab = _Tab(client)
        with self._wake:
            self._tabs[client.client_id] = tab
        client.camera.on_update(lambda camera: self._moved(tab, camera))
        self._moved(tab, client.camera)

    def _disconnected(self, client) -> None:
        with self._wake:
            self._tabs.pop(client.client_id, None)

    def _moved(self, tab: _Tab, camera) -> None:
        if camera.image_width <= 0 or camera.image_height <= 0:  # A hidden canvas.
            return
        view = ViewCamera(
            np.array(camera.position), np.array(camera.wxyz), float(camera.fov),
            float(camera.aspect),
        )  # fmt: skip
        with self._wake:
            tab.camera, tab.version, tab.changed_at = view, tab.version + 1, time.monotonic()
            self._wake.notify_all()
        with self._shadow_lock:
            self._hide_frustum_around(tab, view.position)

    def _hide_frustum_around(self, tab: _Tab, position: np.ndarray) -> None:
        distances = np.linalg.norm(self.split.camera_to_worlds[:, :3, 3] - position, axis=-1)
        nearest = int(np.argmin(distances))
        inside = nearest if distances[nearest] < 0.5 * self._frustum_scale else None
        if inside == tab.inside:
            return
        if tab.shadow is not None:
            tab.shadow.remove()
        tab.inside, tab.shadow = inside, None
        if inside is not None:
            tab.shadow = tab.client.scene.add_frame(
                f"/training_cameras/{inside:03d}", show_axes=False, visible=False
            )

    # The render worker.

    def _key(self, tab: _Tab) -> tuple:
        return tab.version, self.settings, self._model_version

    def _job_for(self, tab: _Tab, now: float) -> tuple[_Job | None, float | None]:
        """A tab's next frame to render, or None and how long until one is due."""
        if tab.camera is None:
            return None, None
        key = self._key(tab)
        view = TabView(key, tab.shown, tab.shown_full, tab.changed_at)
        kind, wait = self._schedule.next_frame(view, now)
        if kind is None:
            return None, wait
        return _Job(tab, key, tab.camera, self._snapshot, kind is FrameKind.FULL), None

    def _next_job(self) -> _Job | None:
        """Waits for a tab to need a frame; None when the viewer closes."""
        with self._wake:
            while not self._stopping:
                waits = []
                if self._snapshot is not None:
                    for tab in list(self._tabs.values()):
                        job, wait = self._job_for(tab, time.monotonic())
                        if job is not None:
                            return job
                        if wait is not None:
                            waits.append(wait)
                self._wake.wait(min(waits) if waits else None)
        return None

    def _work(self) -> None:
        with devices.matmul_precision_scope(self.config):  # The run's, in this thread too.
            while (job := self._next_job()) is not None:
                try:
                    self._render_job(job)
                except Exception as e:  # A tab closed mid-frame, a bad setting: keep serving.
                    print(f"[view] frame not rendered: {type(e).__name__}: {e}", flush=True)
                    with self._wake:
                        job.tab.shown, job.tab.shown_full = job.key, True

    def _render_job(self, job: _Job) -> None:
        settings, snapshot = job.key[1], job.snapshot
        rows = settings.rows if job.full else max(8, settings.rows // PREVIEW_DIVISOR)
        config = self.render_config(settings)

        def still_wanted() -> bool:
            with self._wake:
                return not self._stopping and self._key(job.tab) == job.key

        start = time.monotonic()
        with self._render_lock:
            rendered = render_frame(
                snapshot, job.camera, rows, config, self.intrinsics, self.chunk, self.mesh,
                still_wanted if job.full else None,
            )  # fmt: skip
        if self.training:
            self._pace((rows, job.camera.aspect, settings), time.monotonic() - start)
        if rendered is None:  # The camera moved on: a preview of the new one comes next.
            return
        if job.tab.client.client_id not in self._tabs:  # The tab closed meanwhile.
            return
        image = frame_image(rendered, settings.mode, self.config)
        job.tab.client.scene.set_background_image(
            image, format="jpeg", jpeg_quality=JPEG_QUALITY, depth=composite_depth(rendered, config)
        )
        with self._wake:
            job.tab.shown, job.tab.shown_full = job.key, job.full
            frame = Frame(job.camera, rows, job.full, image)
            self._frames = self._frames[-7:] + [(job.tab.client.client_id, frame)]
            self._wake.notify_all()

    def _pace(self, kind: tuple, seconds: float) -> None:
        """Beside training: when the next frame may start (frame_schedule's pace)."""
        with self._wake:
            self._schedule.rendered(kind, seconds, time.monotonic())
            self._want_params = True

    # Save PNG.

    def _save_png(self, client) -> None:
        with self._wake:
            tab = self._tabs.get(client.client_id) if client is not None else None
            settings, snapshot = self.settings, self._snapshot
        if tab is None or tab.camera is None or snapshot is None:
            return
        config = self.render_config(settings)
        with self._render_lock:
            rendered = render_frame(
                snapshot, tab.camera, settings.rows, config, self.intrinsics, self.chunk,
                self.mesh,
            )  # fmt: skip
        path = self.save_frame(frame_image(rendered, settings.mode, self.config))
        print(f"[view] saved {path}", flush=True)
        client.add_notification("Saved", str(path), auto_close_seconds=5.0)

    def save_frame(self, image: np.ndarray) -> pathlib.Path:
        """Writes image to out_dir/frame_XXXX.png, the next free number; its path."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        taken = [int(p.stem[6:]) for p in self.out_dir.glob("frame_*.png") if p.stem[6:].isdigit()]
        path = self.out_dir / f"frame_{max(taken, default=-1) + 1:04d}.png"
        iio.imwrite(path, image)
        return path


def start_beside_training(config: Config, split: reading.SceneSplit) -> Viewer:
    """The started viewer of `jaxnerf.train --viewer`, on 127.0.0.1:--viewer_port; the
    training loop hands it each step's state (Viewer.offer), and closes it."""
    if jax.process_count() > 1:
        raise ConfigError(
            "--viewer serves one process's run: drop it from multi-process runs and view "
            "their checkpoints with python -m jaxnerf.view --train_dir=... instead."
        )
    viewer = Viewer(
        config, split, "127.0.0.1", config.viewer_port, port_flag="viewer_port", training=True
    ).start()
    print(f"Viewer of the current parameters: {viewer.url}", flush=True)
    return viewer
