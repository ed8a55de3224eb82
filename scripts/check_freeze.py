#!/usr/bin/env python3
"""Fail when installing the plugin changed (or would change) anything that was already installed.

The plugin must go into the LeRobot environment people already have without touching their LeRobot, torch
or anything else: only *new* packages may appear. ``scripts/setup_env.sh`` records ``pip freeze`` of the
stock LeRobot environment, then

* ``check_freeze.py dry-run BEFORE REPORT``: ``REPORT`` is ``pip install --dry-run --report`` of the built
  wheel; fails when pip plans to (re)install any package of ``BEFORE`` (an upgrade, a downgrade or a
  reinstall of LeRobot, torch, huggingface-hub ...);
* ``check_freeze.py compare BEFORE AFTER``: after the real install, fails when a package of ``BEFORE`` is
  missing from ``AFTER`` or has another version.

``scripts/check_install.sh`` runs ``compare`` on stock recipes that lack the LeRobot extras ``lerobot-train``
itself needs (a bare ``pip install lerobot``): ``--allowed REPORT`` is the ``pip install --dry-run --report``
of those extras alone (``lerobot[dataset,training]==VERSION``) in the stock environment, and a change that
report plans on its own (same package, same new version) is allowed and listed apart; ``--summary FILE``
writes the counts as JSON for the script's table.

Standard library only (it runs with the venv's python before anything else is installed).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

#: Packages that may legitimately differ: the plugin itself (reinstalled on every source change).
IGNORED = {"lerobot-policy-anchors"}


def normalize(name: str) -> str:
    """PEP 503 name normalisation (``Foo_bar.baz`` -> ``foo-bar-baz``)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def parse_freeze(text: str) -> dict[str, str]:
    """``pip freeze`` output -> {normalised name: what is installed (version, or the URL/editable spec)}."""
    out: dict[str, str] = {}
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("-e "):
            m = re.search(r"[#&]egg=([A-Za-z0-9_.\-]+)", line)
            if m:
                out[normalize(m.group(1))] = line
            continue
        if " @ " in line:
            name, spec = line.split(" @ ", 1)
            out[normalize(name)] = "@ " + spec.strip()
            continue
        if "==" in line:
            name, version = line.split("==", 1)
            out[normalize(name)] = version.strip()
            continue
        if "===" in line:
            name, version = line.split("===", 1)
            out[normalize(name)] = version.strip()
    return out


def compare(before: dict[str, str], after: dict[str, str]) -> list[str]:
    """What changed among the packages of ``before`` (new packages in ``after`` are fine)."""
    problems = []
    for name, was in sorted(before.items()):
        if name in IGNORED:
            continue
        now = after.get(name)
        if now is None:
            problems.append(f"removed: {name} {was}")
        elif now != was:
            problems.append(f"changed: {name} {was} -> {now}")
    return problems


def planned(report: dict) -> dict[str, str]:
    """{normalised name: version} of everything a ``pip install --dry-run --report`` would install."""
    out = {}
    for item in report.get("install", []):
        meta = item.get("metadata", {})
        name = normalize(meta.get("name", ""))
        if name:
            out[name] = str(meta.get("version"))
    return out


def dry_run_problems(before: dict[str, str], report: dict) -> list[str]:
    """Packages of ``before`` that a ``pip install --dry-run --report`` would install again."""
    return [
        f"would change: {name} {before[name]} -> {version}"
        for name, version in planned(report).items()
        if name in before and name not in IGNORED
    ]


def split_allowed(
    before: dict[str, str], after: dict[str, str], allowed_report: dict | None
) -> tuple[list[str], list[str]]:
    """(problems, allowed): the changes to ``before``, and those that ``allowed_report`` plans by itself.

    A change is allowed only when the allowed install (the LeRobot extras ``lerobot-train`` needs, measured
    alone in the same stock environment) would make exactly that change: the same package to the same
    version. Anything else, removals included, is a problem.
    """
    problems = compare(before, after)
    if not allowed_report:
        return problems, []
    plan = planned(allowed_report)
    allowed, rest = [], []
    for name, was in sorted(before.items()):
        now = after.get(name)
        if name in IGNORED or now is None or now == was:
            continue
        if plan.get(name) == now:
            allowed.append(f"changed by the LeRobot extra alone: {name} {was} -> {now}")
        else:
            extra = f" (the LeRobot extra alone plans {plan[name]})" if name in plan else ""
            rest.append(f"changed: {name} {was} -> {now}{extra}")
    removed = [p for p in problems if p.startswith("removed:")]
    return removed + rest, allowed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("compare", help="pip freeze before vs after the plugin install")
    c.add_argument("before", type=Path, help="pip freeze of the stock environment")
    c.add_argument("after", type=Path, help="pip freeze after installing the plugin")
    c.add_argument(
        "--allowed",
        type=Path,
        default=None,
        help="pip install --dry-run --report JSON of the LeRobot extras lerobot-train needs, alone in the stock "
        "environment: the changes it plans by itself are allowed (listed apart)",
    )
    c.add_argument("--summary", type=Path, default=None, help="write the counts (before, added, changed, allowed) as JSON")
    d = sub.add_parser("dry-run", help="pip freeze before vs a `pip install --dry-run --report` JSON")
    d.add_argument("before", type=Path, help="pip freeze of the stock environment")
    d.add_argument("report", type=Path, help="pip install --dry-run --report JSON of the plugin wheel")
    args = parser.parse_args(argv)

    before = parse_freeze(args.before.read_text())
    if not before:
        print(f"[check_freeze] ERROR: {args.before} lists no packages", file=sys.stderr)
        return 2
    allowed: list[str] = []
    if args.cmd == "compare":
        after = parse_freeze(args.after.read_text())
        report = json.loads(args.allowed.read_text()) if args.allowed else None
        problems, allowed = split_allowed(before, after, report)
        what = "installing the plugin changed the existing environment"
        if args.summary:
            summary = {
                "before": len(before),
                "after": len(after),
                "added": sorted(set(after) - set(before) - IGNORED),
                "changed": problems,
                "allowed": allowed,
            }
            args.summary.write_text(json.dumps(summary, indent=1) + "\n")
        for a in allowed:
            print(f"[check_freeze] allowed: {a}")
    else:
        problems = dry_run_problems(before, json.loads(args.report.read_text()))
        what = "installing the plugin would change the existing environment"
    if problems:
        print(f"[check_freeze] FAIL: {what}:", file=sys.stderr)
        for p in problems:
            print(f"  {p}", file=sys.stderr)
        return 1
    if allowed:
        print(
            f"[check_freeze] ok: of the {len(before)} installed packages only {len(allowed)} changed, each as the "
            f"LeRobot extra lerobot-train needs changes it on its own ({args.cmd})"
        )
        return 0
    print(f"[check_freeze] ok: none of the {len(before)} installed packages changed ({args.cmd})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
