"""The plugin as a user installs it: a wheel, non-editable, into a stock LeRobot environment.

``scripts/setup_env.sh`` builds ``.venvs/lerobot-<version>/`` that way and records ``pip freeze`` before and
after the plugin, plus the ``pip install --dry-run`` report of the wheel. The tests marked ``built_venv``
check that environment (they skip in any other, e.g. a developer's editable ``.venv``); the freeze-check
logic itself is tested everywhere.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
PREFIX = Path(sys.prefix)
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
BUILT = (PREFIX / "freeze-stock.txt").is_file() and (PREFIX / "freeze-plugin.txt").is_file()
built_venv = pytest.mark.skipif(
    not BUILT, reason="not running in an environment built by scripts/setup_env.sh (stock LeRobot + wheel)"
)


def _check_freeze():
    spec = importlib.util.spec_from_file_location("check_freeze", REPO / "scripts" / "check_freeze.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(cmd, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, env=ENV, cwd=cwd, timeout=300)


# ----------------------------------------------------------------------------------------------------
# The before/after check (pure logic: runs in every environment)
# ----------------------------------------------------------------------------------------------------

STOCK = """\
# a comment
lerobot==0.7.1
torch==2.14.1
huggingface_hub==1.33.0
Some.Pkg==1.0
local-thing @ file:///tmp/local_thing-1.0-py3-none-any.whl
"""


def test_freeze_check_accepts_new_packages_only(tmp_path):
    cf = _check_freeze()
    before = tmp_path / "before.txt"
    after = tmp_path / "after.txt"
    before.write_text(STOCK)
    after.write_text(STOCK.replace("Some.Pkg", "some_pkg") + "faiss-cpu==1.9.0\nlerobot_policy_anchors==0.1.0\n")
    assert cf.main(["compare", str(before), str(after)]) == 0  # new packages; a name spelled differently


@pytest.mark.parametrize(
    "after,needle",
    [
        (STOCK.replace("torch==2.14.1", "torch==2.11.0"), "changed: torch 2.14.1 -> 2.11.0"),
        (STOCK.replace("lerobot==0.7.1", "lerobot==0.6.1"), "changed: lerobot 0.7.1 -> 0.6.1"),
        (STOCK.replace("huggingface_hub==1.33.0\n", ""), "removed: huggingface-hub 1.33.0"),
        (STOCK.replace("/local_thing-1.0", "/local_thing-2.0"), "changed: local-thing"),
    ],
    ids=["downgrade", "lerobot", "removed", "url"],
)
def test_freeze_check_fails_on_any_change_to_what_was_installed(tmp_path, capsys, after, needle):
    cf = _check_freeze()
    (tmp_path / "b.txt").write_text(STOCK)
    (tmp_path / "a.txt").write_text(after)
    assert cf.main(["compare", str(tmp_path / "b.txt"), str(tmp_path / "a.txt")]) == 1
    assert needle in capsys.readouterr().err


def test_dry_run_check_flags_a_planned_reinstall(tmp_path, capsys):
    cf = _check_freeze()
    (tmp_path / "b.txt").write_text(STOCK)
    ok = {"install": [{"metadata": {"name": "faiss-cpu", "version": "1.9.0"}}]}
    bad = {"install": [*ok["install"], {"metadata": {"name": "torch", "version": "2.11.0"}}]}
    (tmp_path / "ok.json").write_text(json.dumps(ok))
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    assert cf.main(["dry-run", str(tmp_path / "b.txt"), str(tmp_path / "ok.json")]) == 0
    assert cf.main(["dry-run", str(tmp_path / "b.txt"), str(tmp_path / "bad.json")]) == 1
    assert "would change: torch 2.14.1 -> 2.11.0" in capsys.readouterr().err


def test_changes_the_lerobot_train_extra_makes_alone_are_allowed_and_listed(tmp_path, capsys):
    """scripts/check_install.sh on a bare `pip install lerobot`: the plugin's core needs
    lerobot[dataset,training], whose own dry run (in the same stock venv) may plan a change; only that exact
    change (same package, same version) is allowed, and it is counted apart in the summary."""
    cf = _check_freeze()
    before = STOCK + "fsspec==2026.9.0\n"
    after = before.replace("fsspec==2026.9.0", "fsspec==2026.2.0") + "datasets==4.8.5\n"
    (tmp_path / "b.txt").write_text(before)
    (tmp_path / "a.txt").write_text(after)
    alone = {"install": [{"metadata": {"name": "fsspec", "version": "2026.2.0"}}, {"metadata": {"name": "datasets", "version": "4.8.5"}}]}
    (tmp_path / "alone.json").write_text(json.dumps(alone))
    args = ["compare", str(tmp_path / "b.txt"), str(tmp_path / "a.txt")]
    assert cf.main(args) == 1  # without the measurement it is a change like any other
    assert cf.main([*args, "--allowed", str(tmp_path / "alone.json"), "--summary", str(tmp_path / "s.json")]) == 0
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["changed"] == [] and summary["added"] == ["datasets"]
    assert summary["allowed"] == ["changed by the LeRobot extra alone: fsspec 2026.9.0 -> 2026.2.0"]
    assert summary["before"] == len(cf.parse_freeze(before))
    # Another version than the extra alone plans, or a change it does not plan, still fails.
    (tmp_path / "a2.txt").write_text(after.replace("fsspec==2026.2.0", "fsspec==2025.1.0").replace("torch==2.14.1", "torch==2.11.0"))
    capsys.readouterr()
    assert cf.main(["compare", str(tmp_path / "b.txt"), str(tmp_path / "a2.txt"), "--allowed", str(tmp_path / "alone.json")]) == 1
    err = capsys.readouterr().err
    assert "fsspec 2026.9.0 -> 2025.1.0 (the LeRobot extra alone plans 2026.2.0)" in err and "torch 2.14.1 -> 2.11.0" in err


def test_core_requirements_carry_no_policy_familys_extra():
    """The core is what every user needs: LeRobot with the extras lerobot-train needs and nothing a policy
    family needs (LeRobot's `diffusion` extra brings diffusers, which caps huggingface-hub<2.0 and
    downgraded a 0.7 SmolVLA user's hub 2.7.0 -> 1.33.0). The family extras are the plugin's own extras."""
    import re
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    lerobot = [d for d in project["dependencies"] if re.match(r"lerobot\b", d)]
    assert len(lerobot) == 1
    extras = set(re.search(r"\[(.*?)\]", lerobot[0]).group(1).split(","))
    assert extras == {"dataset", "training"}, lerobot
    optional = project["optional-dependencies"]
    assert optional["diffusion"] == ["lerobot[diffusion]>=0.6.1,<0.8"]
    assert "diffusion" in re.search(r"\[(.*?)\]", optional["all"][0]).group(1).split(",")
    from lerobot_anchors.adapters import adapter_spec

    assert adapter_spec("diffusion").install_command() == "pip install 'lerobot_policy_anchors[diffusion]'"


def test_check_install_recipes_cover_the_stock_setups():
    """scripts/check_install.sh lists at least bare lerobot, lerobot[smolvla], lerobot[pi] and the test recipe."""
    text = (REPO / "scripts" / "check_install.sh").read_text()
    block = text[text.index("RECIPES=(") : text.index("\n)\n", text.index("RECIPES=("))]
    recipes = {line.strip().strip('"').split("|")[0]: line.strip().strip('"').split("|")[1:3] for line in block.splitlines()[1:] if "|" in line}
    assert recipes["bare"] == ["", "-"] and recipes["smolvla"] == ["smolvla", "fetch,language"]
    assert recipes["pi"][0] == "pi" and recipes["diffusion"][0] == "dataset,training,diffusion"


# ----------------------------------------------------------------------------------------------------
# The built environment (stock LeRobot + the plugin wheel)
# ----------------------------------------------------------------------------------------------------


@built_venv
def test_the_plugin_is_the_installed_wheel_not_the_source_tree():
    import lerobot_anchors

    path = Path(lerobot_anchors.__file__).resolve()
    assert "site-packages" in path.parts, path
    assert REPO / "src" not in path.parents
    dist = metadata.distribution("lerobot_policy_anchors")
    direct = json.loads(dist.read_text("direct_url.json") or "{}")
    assert not direct.get("dir_info", {}).get("editable", False), direct
    assert direct.get("url", "").endswith(".whl"), direct  # installed from the built wheel


@pytest.mark.e2e  # runs `pip freeze`
@built_venv
def test_recorded_install_changed_nothing_that_stock_lerobot_installed():
    cf = _check_freeze()
    before = cf.parse_freeze((PREFIX / "freeze-stock.txt").read_text())
    after = cf.parse_freeze((PREFIX / "freeze-plugin.txt").read_text())
    assert cf.compare(before, after) == []
    assert "lerobot-policy-anchors" in after and "lerobot-policy-anchors" not in before
    # And now, at test time: the same LeRobot and torch as the stock install.
    now = cf.parse_freeze(_run([sys.executable, "-m", "pip", "freeze"], cwd=PREFIX).stdout)
    for name in ("lerobot", "torch", "huggingface-hub", "accelerate", "draccus"):
        assert now[name] == before[name], name
    import lerobot

    assert lerobot.__version__ == before["lerobot"]


@built_venv
def test_the_wheels_dry_run_touched_neither_lerobot_nor_torch():
    report = json.loads((PREFIX / "dry-run.json").read_text())
    planned = {item["metadata"]["name"].lower().replace("_", "-") for item in report["install"]}
    assert "lerobot-policy-anchors" in planned
    assert not planned & {"lerobot", "torch", "torchvision", "huggingface-hub", "accelerate"}
    cf = _check_freeze()
    assert cf.dry_run_problems(cf.parse_freeze((PREFIX / "freeze-stock.txt").read_text()), report) == []


@pytest.mark.e2e
def test_discovery_from_outside_the_source_tree(tmp_path):
    """A fresh interpreter started elsewhere finds the plugin through its installed distribution."""
    code = (
        "import sys, lerobot_anchors\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "register_third_party_plugins()\n"
        "print('lerobot_policy_anchors' in sys.modules)\n"
        "print(lerobot_anchors.__file__)\n"
        "print(sorted(EnvConfig.get_known_choices()))\n"
    )
    out = _run([sys.executable, "-c", code], cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    discovered, where, choices = out.stdout.strip().splitlines()[-3:]
    assert discovered == "True"
    assert "fetch_goals" in choices and "metaworld_pairs" in choices
    if BUILT:
        assert "site-packages" in where, where


@pytest.mark.e2e
def test_lerobot_train_help_from_the_installed_console_script(tmp_path):
    out = _run([str(BIN / "lerobot-train"), "--help"], cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "--continual.sampler" in out.stdout and "--continual.steps_per_task" in out.stdout
    assert "--dataset.repo_id" in out.stdout  # still LeRobot's own parser, with the stock flags
