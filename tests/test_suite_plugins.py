"""One table of suites, and a suite from another package.

The fixture package ``tests/fixtures/toy_suite`` (outside ``src/``) declares ``toy_reach`` in the
``lerobot_anchors.suites`` entry-point group; its module registers the env type in LeRobot's own env
registry and the suite in the plugin's. Made visible in this interpreter (``fixtures.visible``), it is
imported by the plugin's registration, built by ``make_suite``, generates a dataset with its scripted
expert, and a continual run trains on that dataset and rolls the policy out in its envs through LeRobot's
``make_env`` (the route of the installed LeRobot), with no edit to the plugin.
"""

from __future__ import annotations

import json
import sys

import pytest
from fixtures.visible import visible_package, write_dist

from lerobot_anchors.envs import common
from lerobot_anchors.envs.common import BUILTIN_SUITES, SUITE_MODULES, SuiteSpec, make_suite, suite_specs

TOY = "toy_reach"
TOY_TASKS = ["reach_left", "reach_right"]


def _forget_toy() -> None:
    """Take ``toy_reach`` out of both registries (LeRobot's env choices and ours) after a test."""
    from lerobot.envs.configs import EnvConfig

    common.SUITES.pop(TOY, None)
    registry = getattr(EnvConfig, "_choice_registry", None)
    if isinstance(registry, dict):
        registry.pop(TOY, None)
    common.reload_suites()


@pytest.fixture
def toy_suite(tmp_path):
    common.reload_suites()
    with visible_package("toy_suite", tmp_path):
        common.reload_suites()
        try:
            yield
        finally:
            _forget_toy()
    common.reload_suites()


def test_the_suite_table_is_the_one_list():
    from lerobot_anchors import plugin
    from lerobot_anchors.envs.extras import EXTRAS

    assert list(BUILTIN_SUITES) == ["fetch_goals", "metaworld_pairs"]
    assert plugin.ENV_MODULES == tuple(s.module for s in BUILTIN_SUITES.values())
    assert dict(SUITE_MODULES) == {n: s.module for n, s in suite_specs().items()}
    for spec in BUILTIN_SUITES.values():
        assert spec.extra in EXTRAS and spec.install_command() == f"pip install 'lerobot_policy_anchors[{spec.extra}]'"
    assert TOY not in suite_specs()


def test_a_third_party_suite_registers_with_lerobot_and_the_plugin(toy_suite):
    from lerobot.envs.configs import EnvConfig

    from lerobot_anchors.plugin import register_envs

    spec = suite_specs()[TOY]
    assert spec == SuiteSpec(TOY, "toy_suite") and spec.origin == "entry point toy_suite"
    assert TOY not in EnvConfig.get_known_choices()
    register_envs()  # what LeRobot triggers when it loads the plugin
    assert TOY in EnvConfig.get_known_choices() and TOY in common.SUITES
    assert TOY in common.available_suites()
    suite = make_suite(TOY, tasks=TOY_TASKS)
    assert suite.task_names() == TOY_TASKS and suite.features()["observation.environment_state"]["shape"] == (4,)
    env_cfg = EnvConfig.get_choice_class(TOY)(task=",".join(TOY_TASKS))
    assert env_cfg.task_list() == TOY_TASKS and set(env_cfg.features) == {"agent_pos", "environment_state", "action"}


def test_broken_third_party_suites_are_logged_not_fatal(tmp_path, monkeypatch, caplog):
    site = tmp_path / "site"
    write_dist(
        site,
        "bad-suites",
        "0.0.1",
        {
            "lerobot_anchors.suites": {
                "ghost": "no_such_suite_module_xyz",
                "fetch_goals": "no_such_suite_module_xyz",
                "notaspec": "lerobot_anchors.envs.common:BUILTIN_SUITES",
            }
        },
    )
    monkeypatch.syspath_prepend(str(site))
    common.reload_suites()
    try:
        with caplog.at_level("WARNING"):
            specs = suite_specs()
            failed = common.import_suite_modules()
        assert specs["fetch_goals"].module == "lerobot_anchors.envs.fetch_goals"  # not taken over
        assert "ghost" in specs and "notaspec" not in specs and failed == ["ghost"]
        assert "already in the suite table" in caplog.text and "not a SuiteSpec" in caplog.text
        assert "could not import suite 'ghost'" in caplog.text
        with pytest.raises(common.SuiteConfigError, match="not a known suite"):
            make_suite("ghost")
    finally:
        sys.path.remove(str(site))
        common.reload_suites()


def test_a_third_party_suite_that_needs_a_missing_module_names_its_install(tmp_path, monkeypatch):
    from lerobot_anchors.envs.extras import MissingExtraError

    pkg = tmp_path / "needy_suite"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("import surely_not_installed_sim_xyz  # noqa: F401\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(
        common,
        "suite_specs",
        lambda: {"needy": SuiteSpec("needy", "needy_suite", requires=("surely_not_installed_sim_xyz",), install="pip install needy-sim")},
    )
    with pytest.raises(MissingExtraError, match="pip install needy-sim"):
        make_suite("needy")


@pytest.mark.integration
def test_a_third_party_suite_end_to_end(toy_suite, tmp_path):
    """Generate a dataset with the suite's expert, then train two tasks on it and evaluate in its envs."""
    from support import TINY_POLICY, run_main

    from lerobot_anchors.data.generate import generate_dataset

    root = tmp_path / "toy_ds"
    report = generate_dataset(
        make_suite(TOY, tasks=TOY_TASKS), TOY_TASKS, episodes_per_task=3, repo_id="local/toy", root=root, seed=0,
        progress=False,
    )
    assert report.complete and report.total_episodes == 6  # the expert reaches every goal
    out = tmp_path / "run"
    res = run_main(
        "lerobot-continual-train",
        "--dataset.repo_id=local/toy",
        f"--dataset.root={root}",
        *TINY_POLICY,
        f"--env.type={TOY}",
        f"--env.task={','.join(TOY_TASKS)}",
        "--continual.tasks=[move the point to the left goal,move the point to the right goal]",
        "--continual.eval.n_episodes=2",
        "--continual.eval.batch_size=2",
        "--continual.sampler=random",
        "--continual.steps_per_task=2",
        "--batch_size=4",
        "--log_freq=0",
        f"--output_dir={out}",
    )
    assert res.returncode == 0, res.stderr[-4000:]
    tasks = sorted((out / "continual" / "tasks").iterdir())
    after_last = json.loads((tasks[-1] / "eval.json").read_text())
    assert set(after_last["success"]) == {"move the point to the left goal", "move the point to the right goal"}
    for r in after_last["success"].values():
        assert 0.0 <= r["success"] <= 1.0
    matrix = json.loads((out / "continual" / "success_matrix.json").read_text())["matrix"]
    assert matrix[0][0] is not None and matrix[1][1] is not None  # rolled out after each task
