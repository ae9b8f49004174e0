"""Serves a live 3D view of a trained run in the browser (viser).

    python -m jaxnerf.view --train_dir=runs/lego [--port=8080] [--host=127.0.0.1]

Open the printed URL; drag to orbit, scroll to zoom, WASD/arrows to fly. The view
renders the newest checkpoint progressively (a quarter resolution while the camera
moves, the full frame once it rests); the side panel picks RGB, depth or opacity, the
resolution, and the sampler's render-time settings, and saves the frame as
train_dir/view/frame_XXXX.png. The training cameras are drawn with their images;
clicking one moves the camera there. Needs viser: pip install -e '.[viewer]'.
Ctrl-C stops the server.
"""

from __future__ import annotations

import threading

from absl import app, flags

from jaxnerf.errors import run_main
from jaxnerf.runs.run_folder import (
    check_run_flags,
    define_run_flags,
    quiet_library_logs,
    restore_run,
)
from jaxnerf.scenes import datasets
from jaxnerf.viewer import live_view, serving


def define_flags() -> None:
    define_run_flags(chunk_help="Rays per render call (0: the run's --chunk, else 4096).")
    flags.DEFINE_integer("port", 8080, "Port to serve the viewer on (0: any free one).")
    flags.DEFINE_string(
        "host", "127.0.0.1", "Address to listen on (0.0.0.0: every interface, e.g. over a LAN)."
    )


def load_viewer(train_dir: str, data_dir: str, host: str, port: int, chunk: int = 0):
    """The viewer of a run's newest checkpoint, not yet started; refuses a taken port
    before loading anything, and a folder without checkpoints."""
    serving.require_viser()
    serving.check_port_free(host, port)
    config, state = restore_run(train_dir, data_dir)
    split = datasets.load_split(config, "train")
    live = live_view.Viewer(config, split, host, port, chunk=chunk)
    live.set_model(int(state.step), state.model)
    return live


def main(argv: list[str]) -> None:
    quiet_library_logs()
    FLAGS = flags.FLAGS
    check_run_flags()
    live = load_viewer(FLAGS.train_dir, FLAGS.data_dir, FLAGS.host, FLAGS.port, FLAGS.chunk)
    live.start()
    print(
        f"Viewing {live.config.train_dir} (step {live.step}) at {live.url}  (Ctrl-C stops)",
        flush=True,
    )
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        print("Viewer stopped.")
    finally:
        live.close()


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
