"""Task-named checkpoint links (``checkpoints/task_<NN>_<slug>``): long tasks with a shared prefix stay apart,
short names are unchanged, and an older run directory (cut slugs) gets today's names on resume."""

from __future__ import annotations

import json
import os

import pytest

from lerobot_anchors.train.state import (
    CKPT_STATE_FILE,
    TASK_SLUG_LEN,
    checkpoint_state,
    legacy_task_checkpoint_name,
    recover_last_checkpoint,
    relink_last,
    task_checkpoint_name,
    task_slug,
    upgrade_task_checkpoint_links,
)

LEFT = "pick up the block and hold it high on the left shelf"
RIGHT = "pick up the block and hold it high on the right shelf"


def test_short_task_names_are_the_names_runs_always_wrote():
    for task in ("push the block to the left", "push the block away from the robot", "joint (all tasks)"):
        assert task_checkpoint_name(2, task) == legacy_task_checkpoint_name(2, task)
    assert task_checkpoint_name(0, "push the block away from the robot") == "task_00_push_the_block_away_from_the_robot"
    assert task_slug("  !!! ") == "task"


def test_long_tasks_with_a_shared_prefix_keep_the_words_that_differ():
    left, right = task_checkpoint_name(0, LEFT), task_checkpoint_name(1, RIGHT)
    # The old names differed only by their index.
    assert legacy_task_checkpoint_name(0, LEFT)[8:] == legacy_task_checkpoint_name(1, RIGHT)[8:]
    assert "left" in left and "right" in right and left[8:] != right[8:]
    for name, task in ((left, LEFT), (right, RIGHT)):
        slug = name[len("task_00_") :]
        assert len(slug) <= TASK_SLUG_LEN and slug.startswith("pick_up")
        assert slug == task_slug(task)  # a function of the task string only: the same after a resume


@pytest.mark.parametrize(
    "a,b",
    [
        ("pick up the red block and put it in the basket on the table", "pick up the blue block and put it in the basket on the table"),
        ("x" * 60 + " one", "x" * 60 + " two"),
        ("put both the alphabet soup and the tomato sauce in the basket", "put both the alphabet soup and the cream cheese in the basket"),
    ],
)
def test_any_two_long_tasks_get_different_slugs(a, b):
    assert task_slug(a) != task_slug(b)
    assert len(task_slug(a)) <= TASK_SLUG_LEN and len(task_slug(b)) <= TASK_SLUG_LEN
    assert task_slug(a) == task_slug(a)


def _checkpoint(root, step: int, n: int, task: str):
    ckpt = root / f"{step:06d}"
    (ckpt / "pretrained_model").mkdir(parents=True)
    (ckpt / "pretrained_model" / "model.safetensors").write_bytes(b"0")
    (ckpt / "training_state").mkdir()
    (ckpt / "training_state" / CKPT_STATE_FILE).write_text(json.dumps(checkpoint_state(n, task, 4, 4, step, {})))
    return ckpt


def test_an_older_run_gets_todays_names_next_to_its_old_links(tmp_path):
    out = tmp_path / "run"
    root = out / "checkpoints"
    c0, c1 = _checkpoint(root, 4, 0, LEFT), _checkpoint(root, 8, 1, RIGHT)
    # What a run written before the new names left: links under the cut slug, and `last`.
    relink_last(c0, name=legacy_task_checkpoint_name(0, LEFT))
    relink_last(c1, name=legacy_task_checkpoint_name(1, RIGHT))
    relink_last(c1)
    assert recover_last_checkpoint(out) == c1.resolve()  # the resume path upgrades the links
    for n, task, ckpt in ((0, LEFT, c0), (1, RIGHT, c1)):
        new, old = root / task_checkpoint_name(n, task), root / legacy_task_checkpoint_name(n, task)
        assert new.is_symlink() and new.resolve() == ckpt.resolve()
        assert old.is_symlink() and old.resolve() == ckpt.resolve()  # kept for the user's own scripts
        assert os.readlink(new) == ckpt.name  # relative, like every link of the run
    assert upgrade_task_checkpoint_links(out) == []  # idempotent


def test_links_to_incomplete_checkpoints_are_left_alone(tmp_path):
    out = tmp_path / "run"
    root = out / "checkpoints"
    ckpt = _checkpoint(root, 4, 0, LEFT)
    (ckpt / "pretrained_model" / "model.safetensors").unlink()  # killed mid-write
    relink_last(ckpt, name=legacy_task_checkpoint_name(0, LEFT))
    assert upgrade_task_checkpoint_links(out) == []
    assert not (root / task_checkpoint_name(0, LEFT)).exists()
    assert upgrade_task_checkpoint_links(tmp_path / "nothing_here") == []
