"""Dependencies point one way: no import cycle between the package's modules, and the layering holds
(the miner knows nothing of training; strategies know nothing of CLIs or the trainer)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PKG = "lerobot_anchors"


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports (at module level or inside functions)."""
    files = {_module_name(p): p for p in (SRC / PKG).rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in files}
    for mod, path in files.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    name = ".".join([*base, node.module] if node.module else base)
                else:
                    name = node.module or ""
                targets = [name] + [f"{name}.{a.name}" for a in node.names]
            for t in targets:
                if t in files and t != mod:
                    graph[mod].add(t)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def _without_package_inits(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """A package ``__init__`` that re-exports its submodules is not a dependency of those submodules:
    count ``a.b.c -> a.b`` only when it names something the package defines itself."""
    return {m: {t for t in deps if not m.startswith(t + ".")} for m, deps in graph.items()}


def test_no_import_cycle_between_modules():
    cycles = _cycles(_without_package_inits(import_graph()))
    assert not cycles, f"import cycles: {cycles}"


@pytest.mark.parametrize(
    "layer,forbidden",
    [
        ("lerobot_anchors.anchors", ("lerobot_anchors.train", "lerobot_anchors.samplers", "lerobot_anchors.cli")),
        ("lerobot_anchors.samplers", ("lerobot_anchors.train", "lerobot_anchors.cli", "lerobot_anchors.config")),
        ("lerobot_anchors.adapters", ("lerobot_anchors.train", "lerobot_anchors.cli", "lerobot_anchors.samplers")),
        ("lerobot_anchors.eval", ("lerobot_anchors.train", "lerobot_anchors.cli")),
    ],
)
def test_layers_do_not_reach_up(layer, forbidden):
    bad = {
        (m, t)
        for m, deps in import_graph().items()
        if m == layer or m.startswith(layer + ".")
        for t in deps
        if any(t == f or t.startswith(f + ".") for f in forbidden)
    }
    assert not bad, bad


def test_the_trainer_has_no_branch_on_a_strategy_name():
    offenders = []
    for path in (SRC / PKG / "train").rglob("*.py"):
        text = path.read_text()
        for needle in ("sampler ==", "sampler !=", "sampler in (", "getattr(self", "hasattr(self"):
            if needle in text:
                offenders.append(f"{path.name}: {needle}")
    assert not offenders, offenders


def test_the_trainer_does_not_import_the_clis():
    """``lerobot_anchors.train`` is the library the CLIs wrap: it must not import ``lerobot_anchors.cli``.
    The error contract both use lives beside ``errors.py`` (``lerobot_anchors.exits``)."""
    bad = sorted(
        (m, t)
        for m, deps in import_graph().items()
        if m == "lerobot_anchors.train" or m.startswith("lerobot_anchors.train.")
        for t in deps
        if t == "lerobot_anchors.cli" or t.startswith("lerobot_anchors.cli.")
    )
    assert not bad, bad
