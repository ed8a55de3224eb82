"""The one error hierarchy (``lerobot_anchors.errors``) and the one exit-code mapping (``lerobot_anchors.exits``).

Every console script maps an exception to its exit code and one-line message through
``exits.exit_contract`` / ``exits.describe``: the cases below check the hierarchy's branches map to 2 / 1 /
128 + signal, and that each installed console script's ``main`` goes through that one function (its
``report`` is spied on) with a usage error that exits 2 on one line naming the flag.
"""

from __future__ import annotations

import signal
import tomllib
from pathlib import Path

import pytest
from support import assert_clean_error, logging_disabled, run_main

from lerobot_anchors import exits
from lerobot_anchors.errors import (
    ContinualConfigError,
    DataError,
    Interrupted,
    NonFiniteError,
    RunError,
    RunStateError,
    UsageError,
)

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def test_the_hierarchy_has_two_bases_and_a_stop():
    from lerobot_anchors.cli.errors import CLIRuntimeError, CLIUsageError
    from lerobot_anchors.data.export.atomic import Terminated
    from lerobot_anchors.train.hub import HubPushError
    from lerobot_anchors.train.peft import MissingPeftError
    from lerobot_anchors.train.state import StopRequested

    for usage in (ContinualConfigError, DataError, MissingPeftError):
        assert issubclass(usage, UsageError) and not issubclass(usage, RunError), usage
    for failed in (RunStateError, NonFiniteError, HubPushError):
        assert issubclass(failed, RunError) and not issubclass(failed, UsageError), failed
    assert issubclass(UsageError, ValueError) and issubclass(
        RunError, RuntimeError
    )  # old `except`s still catch
    assert issubclass(StopRequested, Interrupted) and issubclass(Terminated, Interrupted)
    assert issubclass(Interrupted, KeyboardInterrupt) and not issubclass(Interrupted, Exception)
    assert CLIUsageError is UsageError and CLIRuntimeError is RunError  # the older names, as aliases


def test_describe_maps_each_branch_to_its_exit_code():
    from lerobot_anchors.anchors.memory import MiningMemoryError
    from lerobot_anchors.data.export.atomic import Terminated
    from lerobot_anchors.train.state import StopRequested

    assert exits.describe(DataError("--x: bad\nvalue")) == (2, "--x: bad value")
    assert exits.describe(RunStateError("state.json is corrupt")) == (1, "state.json is corrupt")
    code, line = exits.describe(StopRequested(signal.SIGTERM, "task 1, step 3 of 4"))
    assert code == 143 and line == (
        "stopped at a safe point (task 1, step 3 of 4); continue with the same command and --resume=true."
    )
    assert exits.describe(Terminated(signal.SIGTERM)) == (
        143,
        "interrupted by SIGTERM; nothing was left half-written.",
    )
    assert exits.describe(KeyboardInterrupt())[0] == 130
    # The miner's memory limit names its flag: a usage error (its base), whichever command mines.
    oom = MiningMemoryError("--continual.miner.memory_limit_gb=1e-06: mining needs 3 GB")
    assert exits.describe(oom) == (2, str(oom))
    assert exits.describe(MemoryError())[0] == 1  # a plain out-of-memory is a failed run
    code, line = exits.describe(ZeroDivisionError("x"))
    assert code == 1 and "unexpected" in line and "--debug" in line


def test_the_contract_prints_one_line_and_exits_with_the_code(capsys, monkeypatch):
    monkeypatch.setenv("HF_TOKEN", "hf_secretSECRETsecret123")
    with pytest.raises(SystemExit) as stop, exits.exit_contract("lerobot-anchors-test"):
        raise ContinualConfigError("--continual.x=3 must be <= 2 (token hf_secretSECRETsecret123).")
    assert stop.value.code == 2
    line = assert_clean_error(2, capsys.readouterr().err, 2, "lerobot-anchors-test: error: --continual.x=3")
    assert "secret" not in line and "hf_***" in line
    with pytest.raises(SystemExit) as stop, exits.exit_contract("lerobot-anchors-test"):
        raise RunStateError("continual/state.json is corrupt; delete it.")
    assert stop.value.code == 1
    assert_clean_error(1, capsys.readouterr().err, 1, "failed: continual/state.json", "--debug")
    with pytest.raises(SystemExit) as stop, exits.exit_contract("lerobot-anchors-test", ["--debug"]):
        raise RunStateError("boom")
    err = capsys.readouterr().err
    assert stop.value.code == 1 and "Traceback" in err and "lerobot-anchors-test: failed: boom" in err


def _console_scripts() -> dict[str, str]:
    return tomllib.loads(PYPROJECT.read_text())["project"]["scripts"]


@pytest.fixture()
def reports(monkeypatch) -> list[tuple[str, BaseException]]:
    """Every ``exits.report`` call (the one place an exception becomes an exit code and a line)."""
    seen: list[tuple[str, BaseException]] = []
    real = exits.report

    def spy(prog, exc, **kwargs):
        seen.append((prog, exc))
        return real(prog, exc, **kwargs)

    monkeypatch.setattr(exits, "report", spy)
    return seen


# A flag each script refuses before any work, and what its one line must name.
BAD_FLAGS = {
    "lerobot-anchors-generate": (["--suite=fetch_goal"], ["--suite", "allowed: fetch_goals"]),
    "lerobot-anchors-buffer": (["--action=exprt"], ["--action", "export|push|inspect"]),
    "lerobot-anchors-forecast": (["--seed=3"], ["--policy.path", "is required"]),
    "lerobot-anchors-tasks": (["--heldout_episodes=1"], ["no dataset", "--dataset.repo_id"]),
}


def test_every_console_script_is_covered():
    assert set(_console_scripts()) == {*BAD_FLAGS, "lerobot-continual-train"}


@pytest.mark.parametrize("name", sorted(BAD_FLAGS))
def test_each_cli_refuses_through_the_one_contract(name, reports):
    argv, needles = BAD_FLAGS[name]
    res = run_main(name, *argv)
    assert_clean_error(res.returncode, res.stderr, 2, f"{name}: error:", *needles)
    assert [(prog, type(exc)) for prog, exc in reports] == [(name, UsageError)]


@pytest.mark.integration
def test_the_trainer_refuses_through_the_one_contract(reports, tmp_path):
    """``lerobot-continual-train`` (also ``lerobot-train --continual.*``): a bad ``--continual.*`` value is
    refused by the same function before any data is read, exit 2, one line naming the flag."""
    with logging_disabled():
        res = run_main(
            "lerobot-continual-train",
            "--dataset.repo_id=local/never_read",
            "--policy.type=diffusion",
            "--policy.push_to_hub=false",
            "--continual.tasks=[a,b]",
            "--continual.buffer.budget=-3",
            f"--output_dir={tmp_path / 'run'}",
        )
    assert_clean_error(
        res.returncode, res.stderr, 2, "lerobot-continual-train: error:", "--continual.buffer.budget=-3"
    )
    assert [prog for prog, _ in reports] == ["lerobot-continual-train"]
    assert isinstance(reports[0][1], UsageError)
    assert not (tmp_path / "run").exists()


def _package_exception_classes() -> list[type[BaseException]]:
    """Every exception class the package defines, found by importing each of its modules."""
    import importlib
    import inspect
    import pkgutil

    import lerobot_anchors

    skip = {"lerobot_anchors.adapters.flow"}  # _PrefixReady: control flow inside a forward, never raised out
    found: dict[str, type[BaseException]] = {}
    for mod in pkgutil.walk_packages(lerobot_anchors.__path__, "lerobot_anchors."):
        if mod.name in skip:
            continue
        try:
            module = importlib.import_module(mod.name)
        except ImportError:  # an optional extra (e.g. a suite's simulator) that is not installed here
            continue
        for _, obj in inspect.getmembers(module, inspect.isclass):
            if issubclass(obj, BaseException) and obj.__module__.startswith("lerobot_anchors"):
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return [found[k] for k in sorted(found)]


def test_every_package_error_is_on_one_branch_of_the_hierarchy():
    """No module keeps an exception of its own outside the two bases (or a stop): a new error class that
    forgets its base would map to "unexpected" instead of the exit code its message promises."""
    from lerobot_anchors.envs.extras import MissingExtraError

    classes = _package_exception_classes()
    assert len(classes) >= 15, [c.__name__ for c in classes]
    stray = [
        c.__name__
        for c in classes
        if not issubclass(c, (UsageError, RunError, Interrupted)) and getattr(c, "exit_code", None) not in (1, 2)
    ]
    assert not stray, f"exceptions outside the hierarchy: {stray}"
    # the one that must stay an ImportError (draccus) still maps to 2 through its exit_code
    assert not issubclass(MissingExtraError, ValueError)
    code, line = exits.describe(MissingExtraError("--env.type=fetch_goals needs pip install 'x[fetch]'"))
    assert code == 2 and "pip install" in line


def test_module_errors_map_to_the_code_of_their_branch():
    from lerobot_anchors.anchors.memory import MiningMemoryError
    from lerobot_anchors.data.export.common import BufferExportError, BufferPushError
    from lerobot_anchors.data.generate import GenerationError
    from lerobot_anchors.envs.common import SuiteConfigError

    for usage in (MiningMemoryError, BufferExportError, GenerationError, SuiteConfigError):
        assert exits.describe(usage("--flag=x: bad"))[0] == 2, usage
    assert exits.describe(BufferPushError("push to local/x failed"))[0] == 1
    # a miner memory error is still a MemoryError for code that catches the builtin
    assert issubclass(MiningMemoryError, MemoryError)
