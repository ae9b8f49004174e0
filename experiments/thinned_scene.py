"""A Blender-layout scene with its validation and test splits thinned to evenly spaced
views, the images linked, not copied.

    python -m experiments.thinned_scene --scene=../shared/data/nerf_synthetic/lego \\
        --out=scenes/lego_test25 --test_views=25

For comparisons whose slowest run would take longer to evaluate all 200 of lego's test
views than to train (the hierarchical sampler with a hash field renders a 200x200 view
in about 10 s on a 2-core CPU): 25 evenly spaced views go round the whole orbit, as
the first 25 (--eval_max_images) do not. The training split is kept whole.
"""

from __future__ import annotations

import json
import os
import pathlib

from absl import app, flags

from jaxnerf.errors import ConfigError, DataError, run_main
from jaxnerf.scenes import reading

SPLITS = ("train", "val", "test")


def define_flags() -> None:
    flags.DEFINE_string("scene", None, "A Blender-layout scene (transforms_*.json).")
    flags.DEFINE_string("out", None, "Scene folder to write (new or empty).")
    flags.DEFINE_integer("val_views", 8, "Validation views kept, evenly spaced (0: all).")
    flags.DEFINE_integer("test_views", 25, "Test views kept, evenly spaced (0: all).")


def thin_scene(scene: pathlib.Path, out: pathlib.Path, views: dict[str, int]) -> dict[str, int]:
    """Writes out/transforms_{split}.json with the kept frames, and links to their images
    (resolved, so the copy works from any folder). Returns {split: frames kept}."""
    kept = {}
    for split in SPLITS:
        path = scene / f"transforms_{split}.json"
        if not path.is_file():
            raise DataError(f"--scene={scene}: no {path.name} (a Blender-layout scene).")
        meta = json.loads(path.read_text())
        frames = meta.get("frames") or []
        wanted = views.get(split, 0)
        indices = reading.evenly_spaced_or_all(len(frames), wanted).tolist()
        (out / split).mkdir(parents=True, exist_ok=True)
        new_frames = []
        for n, index in enumerate(indices):
            frame = dict(frames[index])
            source = (scene / f"{frame['file_path']}.png").resolve()
            if not source.is_file():
                raise DataError(f"{path}: frame {index}'s image {source} is missing.")
            os.symlink(source, out / split / f"r_{n}.png")
            frame["file_path"] = f"./{split}/r_{n}"
            new_frames.append(frame)
        meta["frames"] = new_frames
        (out / f"transforms_{split}.json").write_text(json.dumps(meta, indent=4) + "\n")
        kept[split] = len(new_frames)
    return kept


def main(argv: list[str]) -> None:
    del argv
    FLAGS = flags.FLAGS
    if not FLAGS.scene or not FLAGS.out:
        raise ConfigError("--scene=FOLDER and --out=FOLDER are required.")
    out = pathlib.Path(FLAGS.out)
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"--out={out} is not empty; name a new folder.")
    views = {"val": FLAGS.val_views, "test": FLAGS.test_views}
    kept = thin_scene(pathlib.Path(FLAGS.scene), out, views)
    print(f"Wrote {out}: " + ", ".join(f"{split} {count}" for split, count in kept.items()))


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
