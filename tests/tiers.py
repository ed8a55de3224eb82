"""Test tiers, as a pytest plugin (loaded by tests/conftest.py; ``-p tiers`` loads it on its own).

* ``unit`` (the default of every test without a tier mark): pure functions and in-process code. It may not
  start a process: the guard below fails a unit test that calls ``subprocess``, ``os.system``, an
  ``os.exec*``/``os.posix_spawn*`` or a multiprocessing spawn, naming the call. Interpreter starts are the
  cost the tiers exist to keep out of the fast tier (each import of LeRobot's training stack is ~30 s of CPU).
* ``integration``: the real pipeline on tiny data, in-process (``lerobot_anchors.cli.*.main`` through
  ``support.run_main``, ``train.entry``), expensive runs shared per session.
* ``e2e``: real console scripts as processes (install contract, torchrun, real signals, the hub CLI).

``./scripts/test.sh`` runs ``unit`` + ``integration``; ``./scripts/test.sh --all`` adds ``e2e``.
"""

from __future__ import annotations

import multiprocessing.util
import os
import subprocess

import pytest

TIERS = ("unit", "integration", "e2e")


def pytest_addoption(parser) -> None:
    parser.addoption(
        "--shuffle",
        type=int,
        default=None,
        metavar="SEED",
        help="run the test modules, and the tests inside each module, in an order drawn with SEED "
        "(modules stay together, so module- and session-scoped fixtures are still built once)",
    )


def pytest_configure(config) -> None:
    for name, what in (
        ("unit", "pure functions and in-process code; starts no process (the default tier)"),
        ("integration", "the real pipeline on tiny data, in-process"),
        ("e2e", "real console scripts as processes"),
    ):
        config.addinivalue_line("markers", f"{name}: {what}")


def tier_of(item) -> str:
    """The tier of a collected test: its one tier mark (its own, its class's or its module's), ``unit``
    when it has none. Two tier marks on one test are refused: ``-m`` would select it in both tiers."""
    tiers = {m.name for m in item.iter_markers() if m.name in TIERS}
    if len(tiers) > 1:
        raise pytest.UsageError(f"{item.nodeid} has several tier marks: {sorted(tiers)}; give it one")
    return tiers.pop() if tiers else "unit"


def shuffled(items: list, seed: int) -> list:
    """``items`` grouped by module, the modules and the items inside each in a seeded random order."""
    import random

    rng = random.Random(seed)
    modules: dict[str, list] = {}
    for item in items:
        modules.setdefault(item.nodeid.split("::", 1)[0], []).append(item)
    order = list(modules)
    rng.shuffle(order)
    out = []
    for name in order:
        group = modules[name]
        rng.shuffle(group)
        out.extend(group)
    return out


def pytest_report_collectionfinish(config, start_path, items) -> str | None:
    """Say the order's seed in the log, so a failure that only a shuffled order shows can be replayed."""
    seed = config.getoption("shuffle")
    return None if seed is None else f"tests in a shuffled order: --shuffle={seed} replays it"


def pytest_collection_modifyitems(config, items) -> None:
    seed = config.getoption("shuffle")
    if seed is not None:
        items[:] = shuffled(items, seed)
    for item in items:
        tier = tier_of(item)
        if tier == "unit" and not item.get_closest_marker("unit"):
            item.add_marker(pytest.mark.unit)


class InterpreterStart(AssertionError):
    """A unit test started a process."""


def _refuse(what: str):
    def _blocked(*args, **kwargs):
        cmd = next((a for a in args if isinstance(a, list | tuple | str | bytes | os.PathLike)), "")
        shown = " ".join(map(str, cmd)) if isinstance(cmd, list | tuple) else str(cmd)
        raise InterpreterStart(
            f"a unit test may not start a process ({what}: {shown[:200]!r}); mark the test "
            "@pytest.mark.e2e (a real console script) or run the code in-process (support.run_main)"
        )

    return _blocked


_GUARDED: list[tuple[object, str]] = [
    (subprocess.Popen, "_execute_child"),
    (os, "system"),
    *[(os, n) for n in ("posix_spawn", "posix_spawnp", "execv", "execve", "execvp", "execvpe", "execl", "execlp")
      if hasattr(os, n)],
    (multiprocessing.util, "spawnv_passfds"),
]
_ORIGINALS = {(id(owner), name): getattr(owner, name) for owner, name in _GUARDED}


def unguarded(monkeypatch) -> None:
    """Put the real process-starting functions back for the rest of this test (tests/test_tiers.py
    runs an inner session that installs its own guard)."""
    for owner, name in _GUARDED:
        monkeypatch.setattr(owner, name, _ORIGINALS[(id(owner), name)])


@pytest.fixture(autouse=True)
def _no_process_in_unit_tests(request, monkeypatch):
    """Fail any ``unit`` test that starts a process (the guard is tested in tests/test_tiers.py)."""
    if tier_of(request.node) != "unit":
        yield
        return
    for owner, name in _GUARDED:
        what = {"_execute_child": "subprocess", "spawnv_passfds": "multiprocessing spawn"}.get(name, f"os.{name}")
        monkeypatch.setattr(owner, name, _refuse(what))
    yield
