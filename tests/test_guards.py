"""The training loop's guards (jaxnerf/runs/guards.py), on their own: counting, verdicts and
the counters they hand to checkpoints. The loop's use of them is tested end to end in
test_faults.py (non-finite steps, blank renders and their restart, resumed runs)."""

import dataclasses

import pytest

from jaxnerf.config import Config
from jaxnerf.errors import TrainingError
from jaxnerf.runs import guards


def test_nonfinite_guard_counts_in_a_row_and_gives_up_at_the_limit():
    guard = guards.NonfiniteGuard(max_in_a_row=3)
    assert guard.observe(1, finite=False, loss=float("nan"))["in_a_row"] == 1
    assert guard.observe(2, finite=False, loss=float("inf"))["event"] == "nonfinite_step_skipped"
    guard.check(2, last_good_step=0, directory="ckpt")  # Two in a row: goes on.
    assert guard.observe(3, finite=True, loss=0.1) is None
    assert guard.counters() == {"nonfinite_in_a_row": 0}  # A finite step resets the count.
    for step in (4, 5, 6):
        row = guard.observe(step, finite=False, loss=float("nan"))
    assert row == {"step": 6, "event": "nonfinite_step_skipped", "loss": row["loss"], "in_a_row": 3}
    with pytest.raises(TrainingError, match="non-finite for 3 steps in a row.*step 6.*step 2"):
        guard.check(6, last_good_step=2, directory="ckpt")
    resumed = guards.NonfiniteGuard(max_in_a_row=3)
    resumed.restore(guard.counters())
    assert resumed.in_a_row == 3
    resumed.restore({})
    assert resumed.in_a_row == 0


def _blank_config(**overrides) -> Config:
    fields = dict(blank_check_steps=10, blank_patience=3, blank_restarts=1, seed=7)
    return Config(**{**fields, **overrides})


def test_blank_guard_restarts_after_patience_steps_then_warns():
    guard = guards.BlankGuard(_blank_config())
    opaque, mixed = (0.999, 1.0), (0.0, 1.0)  # Blender: all-opaque batches are blank.
    verdicts = [guard.observe(s, True, *opaque) for s in (1, 2)]
    verdicts.append(guard.observe(3, True, *mixed))  # A normal batch resets the count.
    verdicts += [guard.observe(s, True, *opaque) for s in (4, 5, 6)]
    assert verdicts[:5] == [guards.Verdict.GO_ON] * 5 and verdicts[5] is guards.Verdict.RESTART
    assert guard.counters() == {"seed": 7, "blank_restarts": 0, "blank_in_a_row": 3}
    guard.restart()
    assert guard.seed == 8 and guard.attempt_config.seed == 8 and guard.config.seed == 7
    assert guard.counters() == {"seed": 8, "blank_restarts": 1, "blank_in_a_row": 0}
    resumed = guards.BlankGuard(_blank_config())
    resumed.restore(guard.counters())
    assert resumed.counters() == guard.counters() and resumed.seed == 8
    again = [guard.observe(s, True, *opaque) for s in (1, 2, 3)]
    assert again[-1] is guards.Verdict.WARN  # No restart left.


def test_blank_guard_ignores_late_and_nonfinite_steps_and_may_not_restart():
    guard = guards.BlankGuard(_blank_config(blank_check_steps=2))
    blank = (0.0, 0.001)
    assert guard.observe(1, False, *blank) is guards.Verdict.GO_ON and guard.in_a_row == 0
    guard.observe(2, True, *blank)
    assert guard.observe(3, True, *blank) is guards.Verdict.GO_ON and guard.in_a_row == 1
    single = guards.BlankGuard(_blank_config(), can_restart=False)
    assert [single.observe(s, True, *blank) for s in (1, 2, 3)][-1] is guards.Verdict.WARN
    objects = guards.BlankGuard(dataclasses.replace(_blank_config(), dataset="deepvoxels"))
    assert [objects.observe(s, True, 0.999, 1.0) for s in (1, 2, 3)][-1] is guards.Verdict.RESTART
    # Forward-facing scenes fill the frame: all-opaque batches are normal there.
    llff = guards.BlankGuard(dataclasses.replace(_blank_config(), dataset="llff"))
    assert all(llff.observe(s, True, 0.999, 1.0) is guards.Verdict.GO_ON for s in (1, 2, 3))


def test_an_all_opaque_render_is_blank_only_where_the_images_show_empty_space(tmp_path):
    from jaxnerf.scenes import blender_reader, builtin

    rgba = builtin.write_builtin_scene(tmp_path / "rgba", image_size=8, num_train=2,
                                       num_val=1, num_test=1)  # fmt: skip
    blender = _blank_config()
    split = blender_reader.load_blender(rgba, "train")
    assert guards.background_is_empty(blender, split)
    # The same views as RGB photos (a capture's): every pixel shows something.
    photos = dataclasses.replace(split, channels=3, alpha=None)
    assert not guards.background_is_empty(blender, photos)
    captured = guards.BlankGuard(blender, empty_background=False)
    assert all(captured.observe(s, True, 0.999, 1.0) is guards.Verdict.GO_ON for s in (1, 2, 3))
    assert [captured.observe(s, True, 0.0, 0.001) for s in (4, 5, 6)][-1] is not (
        guards.Verdict.GO_ON
    )  # A transparent render is blank everywhere.
    llff = dataclasses.replace(blender, dataset="llff")
    assert not guards.background_is_empty(llff, split)
    assert guards.background_is_empty(dataclasses.replace(blender, dataset="deepvoxels"), photos)
