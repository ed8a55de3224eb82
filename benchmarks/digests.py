"""Digests of a fixed set of tiny runs: evidence that a refactor changed no behaviour.

A refactor of ``src/`` should leave every run bit-for-bit where it was: the same buffer manifests (which
frames were kept, why, with what scores), the same success and loss matrices, the same final weights, the
same anchor concentration. The test suite asserts properties of runs; this script records what the runs
*produced*, as sha256 digests, so the tree before a refactor and the tree after it can be compared run by
run. It is a maintainer tool (benchmark tier), not a test.

The runs, all tiny (the tests' ~30k-parameter diffusion policy, tens of steps, 2 evaluation episodes):

* ``kill_resume/uninterrupted`` and ``kill_resume/faulted``: a 2-task AnchorER run on fetch_goals state data
  with ``save_freq`` checkpoints and evaluation, and the same run killed (``LEROBOT_ANCHORS_CRASH_AT``: a
  hard ``os._exit``) before the first checkpoint, mid-task past a checkpoint, during mining at the task
  boundary, mid-task 1 and during an evaluation, resumed with ``--resume=true`` each time, to the end;
* ``ddp``: the 2-process run under ``torchrun`` (tests/test_trainer_e2e.py's), with its per-rank digests;
* ``own_loop``: ``examples/own_loop.py`` from scratch on the tests' low-dim tiny dataset, 3 tasks;
* ``strategy/<name>``: one 3-task run per built-in replay strategy of the tree under test's registry
  (``samplers.registry.BUILTIN``), with a 30 % buffer so mining and replay happen.

Digests per run: every ``buffer_manifest.json`` (sha256 of the file bytes; a manifest that names a local
path or a wall-clock time is digested as canonical JSON without those fields, and the JSON says which),
every ``replay_counts.json``, the success matrix (canonical JSON), the loss matrix (rounded to 6 decimals),
the final weights (sha256 over ``model.safetensors``' tensors in sorted key order: name, dtype, shape and
bytes, so metadata cannot matter) and the anchor concentration of each boundary (``buffer_stats.json``).
At these sizes the tiny policy succeeds in no evaluation episode: the success matrices are zeros and check
only which entries were evaluated; the loss matrices (held-out losses), weights and manifests carry the
signal. ``tests/reliability_helpers.py``'s ``outcome`` compares the same artifacts inside the suite.

How the runs are started: the console scripts' ``main()`` in one child interpreter per tree
(``tests/support.py``'s ``run_main``; a killed command is a forked child, ``run_forked``, so the kill is a
real process exit), because each new interpreter re-imports LeRobot's training stack (~20 s of CPU); the
DDP run is ``torchrun`` with two real processes. Every child has ``--src`` first on ``PYTHONPATH`` (it wins
over the venv's installed copy) and checks that it imported ``lerobot_anchors`` from there. The datasets
(tests/support.py's ``make_lowdim_dataset`` and a 3-task x 4-demo fetch_goals set) are built once, with the
repository's own ``src/``, into ``--work`` and reused by every later invocation, so both trees train on the
same bytes. About 3 minutes of CPU per tree (6-7 minutes of wall time on a busy 2-core machine).

Usage, before and after a refactor (the pre-change tree e.g. from ``git archive <commit> | tar -x -C old``)::

    OMP_NUM_THREADS=1 python benchmarks/digests.py --src=old/src --examples=old/examples --out before.json
    OMP_NUM_THREADS=1 python benchmarks/digests.py --out after.json        # this checkout's src/, examples/
    python benchmarks/digests.py --compare before.json after.json          # exit 1 when any digest differs

``--only kill_resume,ddp,own_loop,strategies`` runs a subset. The JSON holds no absolute paths.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
GROUPS = ("kill_resume", "ddp", "own_loop", "strategies")
#: The registry's built-ins at the time of writing; used only when the tree under test has no
#: ``lerobot_anchors.samplers.registry.BUILTIN`` to read them from.
FALLBACK_STRATEGIES = (
    "none", "fixed", "random", "anchor", "random_minus_anchors", "anchor_no_disagreement", "mir", "gss", "joint",
)  # fmt: skip
#: Strategies that keep no past frames: ``--continual.miner.measure_concentration`` has nothing to measure.
NO_BUFFER = {"none", "joint"}
CRASH_ENV = "LEROBOT_ANCHORS_CRASH_AT"  # lerobot_anchors.train.state.CRASH_ENV
CRASH_RC = 17  # maybe_crash's os._exit code
#: Kill points of the faulted run (2 tasks x 4 steps, save_freq 2), in order; each command resumes the last.
FAULTS = ("step:1", "step:3", "mining:1", "step:5", "eval:1")
COMMAND_TIMEOUT_S = 900.0
LOWDIM = ("local/tiny", "tiny")  # repo_id, folder under <work>/data
FETCH = ("local/fg", "fg")


# ---------------------------------------------------------------------------------------------------------
# Digests (standard library only: the same code digests both trees' outputs)
# ---------------------------------------------------------------------------------------------------------
def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def canonical(obj: Any) -> bytes:
    """One byte string per JSON value: sorted keys, no whitespace."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True).encode()


def safetensors_digest(path: Path) -> str:
    """sha256 over the tensors of a ``.safetensors`` file in sorted key order (each: name, dtype, shape,
    raw bytes), read from the format's header, so ``__metadata__`` or the tensor order cannot matter."""
    data = path.read_bytes()
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    body = data[8 + n :]
    h = hashlib.sha256()
    for key in sorted(k for k in header if k != "__metadata__"):
        info = header[key]
        start, end = info["data_offsets"]
        h.update(canonical([key, info["dtype"], info["shape"]]))
        h.update(body[start:end])
    return h.hexdigest()


_TIME_KEY = re.compile(r"(^|_)(time|timestamp|wall|wall_s|created|date|elapsed|duration|seconds)($|_)", re.I)


def _scrub(obj: Any, roots: tuple[str, ...], where: str, dropped: list[str]) -> Any:
    """``obj`` without wall-clock fields (by key name) and with local paths (strings under ``roots``)
    dropped; ``dropped`` collects the JSON paths removed."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            path = f"{where}.{k}"
            if _TIME_KEY.search(str(k)):
                dropped.append(path)
                continue
            out[k] = _scrub(v, roots, path, dropped)
        return out
    if isinstance(obj, list):
        return [_scrub(v, roots, f"{where}[{i}]", dropped) for i, v in enumerate(obj)]
    if isinstance(obj, str) and any(r and r in obj for r in roots):
        dropped.append(where)
        return "<path>"
    return obj


def manifest_digest(path: Path, roots: tuple[str, ...]) -> dict[str, Any]:
    """sha256 of the manifest's bytes, or of its canonical JSON without wall-clock/path fields when it has
    any (``canonical_without`` lists them)."""
    raw = path.read_bytes()
    dropped: list[str] = []
    scrubbed = _scrub(json.loads(raw), roots, "$", dropped)
    if not dropped:
        return {"sha256": sha256_bytes(raw)}
    return {"sha256": sha256_bytes(canonical(scrubbed)), "canonical_without": dropped}


def _round(x: Any, places: int = 6) -> Any:
    if isinstance(x, float):
        return round(x, places)
    if isinstance(x, list):
        return [_round(v, places) for v in x]
    if isinstance(x, dict):
        return {k: _round(v, places) for k, v in x.items()}
    return x


def _read(path: Path) -> Any:
    return json.loads(path.read_text())


def run_digests(out: Path, roots: tuple[str, ...], weights: Path | None = None) -> dict[str, Any]:
    """The digests of one run's output folder (see the module docstring). ``weights``: the final
    ``model.safetensors`` when it is not ``checkpoints/last``'s."""
    if not out.is_dir():
        return {"missing": "the run wrote no output folder"}
    cdir = out / "continual"
    tasks = sorted((cdir / "tasks").iterdir()) if (cdir / "tasks").is_dir() else []
    d: dict[str, Any] = {
        "manifests": {t.name: manifest_digest(t / "buffer_manifest.json", roots)
                      for t in tasks if (t / "buffer_manifest.json").is_file()},
        "replay_counts": {t.name: sha256_bytes(canonical(_read(t / "replay_counts.json")))
                          for t in tasks if (t / "replay_counts.json").is_file()},
    }  # fmt: skip
    if (cdir / "success_matrix.json").is_file():
        d["success_matrix"] = sha256_bytes(canonical(_read(cdir / "success_matrix.json")))
    if (cdir / "loss_matrix.json").is_file():
        d["loss_matrix"] = sha256_bytes(canonical(_round(_read(cdir / "loss_matrix.json"))))
    concentration = {
        t.name: _round(_read(t / "buffer_stats.json").get("anchor_concentration"), 9)
        for t in tasks
        if (t / "buffer_stats.json").is_file()
    }
    if concentration:
        d["anchor_concentration"] = concentration
    ranks = {t.name: [_read(p) for p in sorted((t / "ranks").glob("rank*.json"))] for t in tasks}
    if any(len(r) > 1 for r in ranks.values()):  # a multi-process run: each rank's digest of its buffer
        d["rank_digests"] = {
            name: {
                "ranks": [x.get("rank") for x in r],
                "agree": len({(x.get("sha256"), x.get("n")) for x in r}) == 1,
                "sha256": r[0].get("sha256") if r else None,
            }
            for name, r in ranks.items()
        }
    own = {
        t.name: sha256_bytes(canonical(_round(_read(t / "own_loop.json"))))
        for t in tasks
        if (t / "own_loop.json").is_file()
    }
    if own:
        d["own_loop_records"] = own
    weights = weights or out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"
    d["weights"] = safetensors_digest(weights) if weights.is_file() else None
    return d


def tree_digest(root: Path) -> str:
    """sha256 over every file of a folder (relative path and bytes, in path order)."""
    h = hashlib.sha256()
    for p in sorted(x for x in root.rglob("*") if x.is_file()):
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------------------
# The runs' flags (from tests/support.py: the tests' tiny policy and datasets, spelled out once)
# ---------------------------------------------------------------------------------------------------------
def _support(with_src: bool = True):
    """tests/support.py of this repository (its flags and environment). The parent puts this repo's src/
    first on its path too (``with_src``); a child keeps ``--src`` (its ``PYTHONPATH``) first."""
    for p in (REPO_ROOT / "tests", *([REPO_ROOT / "src"] if with_src else [])):
        if str(p) not in sys.path:
            sys.path.insert(0, str(p))
    import support

    return support


def one_episode(flags: list[str]) -> list[str]:
    """``flags`` with 1 evaluation episode per entry (evaluation is most of a tiny run's CPU)."""
    swap = {"--continual.eval.n_episodes=": "1", "--continual.eval.batch_size=": "1"}
    return [next((k + v for k, v in swap.items() if f.startswith(k)), f) for f in flags]


def kill_resume_flags(fetch: tuple[str, Path], out: Path) -> list[str]:
    """tests/test_reliability.py's fault run: 2 fetch_goals tasks x 4 steps, save_freq 2, 1 eval episode."""
    s = _support()
    return one_episode(s.fetch_run_flags(fetch, sampler="anchor", n_tasks=2, steps=4,
                                         extra=["--continual.save_freq=2", f"--output_dir={out}"]))  # fmt: skip


def strategy_flags(fetch: tuple[str, Path], out: Path) -> list[str]:
    """One 3-task run, 4 steps a task, 30 % buffer, ``k=3``, 1 eval episode; the child fills in
    ``{sampler}``."""
    s = _support()
    return one_episode(
        s.fetch_run_flags(fetch, sampler="{sampler}", n_tasks=3, steps=4, extra=[f"--output_dir={out}"])
    )


def own_loop_argv(lowdim: tuple[str, Path], out: Path) -> list[str]:
    repo_id, root = lowdim
    s = _support()
    return [f"--dataset={repo_id}@{root}", f"--tasks={'|'.join(s.TINY_TASKS)}", "--sampler=anchor",
            "--budget=0.3", "--miner_k=3", "--seed=7", "--batch_size=8", "--steps_per_task=4",
            f"--output_dir={out}"]  # fmt: skip


# ---------------------------------------------------------------------------------------------------------
# Child processes
# ---------------------------------------------------------------------------------------------------------
def child_env(src: Path, **overrides: str | None) -> dict[str, str]:
    """tests/support.py's environment (one thread, offline, ...) with ``src`` first on ``PYTHONPATH``."""
    env = _support().cli_env(**{CRASH_ENV: None, "LEROBOT_ANCHORS_SIGNAL_AT": None, **overrides})
    env["PYTHONPATH"] = os.pathsep.join([str(src), *filter(None, [os.environ.get("PYTHONPATH")])])
    return env


def _import_check(src: Path) -> dict[str, Any]:
    """Where this process imported the plugin from; exits when it is not ``src``."""
    import lerobot_anchors

    got = Path(lerobot_anchors.__file__).resolve().parent.parent
    ok = got == src.resolve()
    if ok and (src / "lerobot_policy_anchors").is_dir():
        import lerobot_policy_anchors

        ok = Path(lerobot_policy_anchors.__file__).resolve().parent.parent == src.resolve()
    if not ok:
        sys.exit(f"digests: the child imported lerobot_anchors from {got}, not from --src={src}")
    return {"imports_from_src": True}


DDP_DRIVER = '''"""lerobot-continual-train for torchrun, after checking where lerobot_anchors comes from."""
import json, os, sys
from pathlib import Path
import lerobot_anchors
src = Path(os.environ["DIGESTS_SRC"]).resolve()
ok = Path(lerobot_anchors.__file__).resolve().parent.parent == src
Path(os.environ["DIGESTS_IMPORTS"], "ddp_rank" + os.environ.get("RANK", "0") + ".json").write_text(json.dumps(ok))
if not ok:
    sys.exit("digests: lerobot_anchors imported from " + lerobot_anchors.__file__ + ", not from " + str(src))
from lerobot_anchors.cli.train import main
sys.argv[0] = "lerobot-continual-train"
sys.exit(main())
'''


def _run_command(support, c: dict[str, Any], env: dict[str, str]) -> tuple[int, str]:
    """One planned command in this interpreter: ``own_loop.py``'s ``main``, a forked console script (for
    the kills: a real process exit) or the console script's ``main`` (``run_main``). Returns (rc, stderr)."""
    if c.get("example"):
        import importlib.util

        spec = importlib.util.spec_from_file_location("own_loop", c["example"])
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        with support.logging_disabled():
            try:
                return module.main(c["args"]), ""
            except SystemExit as e:  # argparse
                return e.code, ""
    if c.get("forked"):
        res = support.run_forked("lerobot-continual-train", *c["args"], env=env, timeout=COMMAND_TIMEOUT_S)
        return res.returncode, res.stderr
    with support.logging_disabled(), support.draccus_help_cached():
        res = support.run_main("lerobot-continual-train", *c["args"], env=env)
    return res.returncode, res.stderr


def child_main(plan_file: Path) -> int:
    """The child: run the plan's commands in this interpreter (``--src`` first on its path), write what
    happened to ``result.json`` next to the plan."""
    plan = _read(plan_file)
    src = Path(plan["src"])
    result: dict[str, Any] = {"commands": [], **_import_check(src)}
    support = _support(with_src=False)  # after the check: its lerobot_anchors import must come from --src too
    from importlib.metadata import version

    result["versions"] = {p: version(p) for p in ("lerobot", "torch")}
    if plan.get("strategies"):
        try:
            from lerobot_anchors.samplers.registry import BUILTIN

            result["strategies"] = list(BUILTIN)
            result["strategies_from"] = "registry"
        except ImportError:
            result["strategies"] = list(FALLBACK_STRATEGIES)
            result["strategies_from"] = "fixed list (the tree has no samplers.registry.BUILTIN)"
    commands = list(plan["commands"])
    for name in result.get("strategies", []):
        tmpl = plan["strategies"]
        args = [a.replace("{sampler}", name) for a in tmpl["args"]]  # the sampler flag and --output_dir
        if name not in NO_BUFFER and name != "anchor":  # AnchorER measures it anyway
            args.append("--continual.miner.measure_concentration=true")
        out = tmpl["out"].replace("{sampler}", name)
        commands.append({"run": f"strategy/{name}", "out": out, "args": args, "expect_rc": 0})
    result["planned"] = [{"run": c["run"], "out": c["out"]} for c in commands]
    for c in commands:
        t0 = time.monotonic()
        env = {k: v for k, v in os.environ.items()}
        env.pop(CRASH_ENV, None)
        env.update(c.get("env", {}))
        try:
            rc, stderr = _run_command(support, c, env)
        except Exception:  # noqa: BLE001 - a run that raises is a result (its traceback), not the end of the child
            import traceback

            rc, stderr = "exception", traceback.format_exc()
        ok = rc == c["expect_rc"]
        result["commands"].append({"run": c["run"], "step": c.get("step", ""), "rc": rc, "ok": ok,
                                   "seconds": round(time.monotonic() - t0, 1),
                                   **({} if ok else {"stderr_tail": stderr[-3000:]})})  # fmt: skip
        print(f"  {c['run']:32s} {c.get('step', ''):10s} rc={rc} {'ok' if ok else 'UNEXPECTED'} "
              f"{time.monotonic() - t0:6.1f} s", flush=True)  # fmt: skip
    (plan_file.parent / "result.json").write_text(json.dumps(result, indent=1))
    return 0


# ---------------------------------------------------------------------------------------------------------
# The parent
# ---------------------------------------------------------------------------------------------------------
def build_datasets(work: Path) -> dict[str, Any]:
    """The tiny low-dim dataset and the fetch_goals set, built once (with this repository's src/) into
    ``<work>/data``; returns their digests."""
    data = work / "data"
    done = data / "complete.json"
    if not done.is_file():
        shutil.rmtree(data, ignore_errors=True)
        data.mkdir(parents=True)
        code = (
            "import sys; from pathlib import Path; sys.path.insert(0, sys.argv[2]);\n"
            "import support\n"
            "from lerobot_anchors.data.generate import generate_dataset\n"
            "from lerobot_anchors.envs.common import make_suite\n"
            "d = Path(sys.argv[1])\n"
            f"support.make_lowdim_dataset(d / {LOWDIM[1]!r}, {LOWDIM[0]!r})\n"
            "generate_dataset(make_suite('fetch_goals', tasks=support.FETCH_SHORT), support.FETCH_SHORT,\n"
            f"    episodes_per_task=4, repo_id={FETCH[0]!r}, root=d / {FETCH[1]!r}, seed=0, progress=False)\n"
        )
        print("building the datasets (once per --work) with this repository's src/ ...", flush=True)
        res = subprocess.run([sys.executable, "-c", code, str(data), str(REPO_ROOT / "tests")],
                             env=child_env(REPO_ROOT / "src"), capture_output=True, text=True, timeout=900)  # fmt: skip
        if res.returncode != 0:
            sys.exit(f"digests: building the datasets failed:\n{res.stderr[-4000:]}")
        digests = {name: tree_digest(data / name) for name in (LOWDIM[1], FETCH[1])}
        done.write_text(json.dumps(digests, indent=1))
    return _read(done)


def _label(path: Path, placeholder: str) -> str:
    """``path`` relative to the repository when inside it, else ``placeholder`` (no absolute paths)."""
    try:
        return path.resolve().relative_to(REPO_ROOT).as_posix()
    except ValueError:
        return placeholder


def run_all(a: argparse.Namespace) -> dict[str, Any]:
    src, examples, work = Path(a.src).resolve(), Path(a.examples).resolve(), Path(a.work).resolve()
    if not (src / "lerobot_anchors" / "__init__.py").is_file():
        sys.exit(f"digests: --src={a.src} holds no lerobot_anchors package; point it at a tree's src/ folder")
    only = set(a.only.split(",")) if a.only else set(GROUPS)
    if only - set(GROUPS):
        sys.exit(
            f"digests: --only={a.only}: unknown group(s) {sorted(only - set(GROUPS))}; choose from {GROUPS}"
        )
    if "own_loop" in only and not (examples / "own_loop.py").is_file():
        sys.exit(
            f"digests: --examples={a.examples} holds no own_loop.py; point it at a tree's examples/ folder"
        )
    t_start = time.monotonic()
    datasets = build_datasets(work)
    timing: dict[str, float] = {"datasets_s": round(time.monotonic() - t_start, 1)}
    lowdim = (LOWDIM[0], work / "data" / LOWDIM[1])
    fetch = (FETCH[0], work / "data" / FETCH[1])
    runs_dir = (
        work / "runs" / re.sub(r"[^A-Za-z0-9_.-]", "_", a.tag or (Path(a.out).stem if a.out else "run"))
    )
    shutil.rmtree(runs_dir, ignore_errors=True)
    runs_dir.mkdir(parents=True)
    outs: dict[str, Path] = {}
    commands: list[dict[str, Any]] = []
    if "kill_resume" in only:
        outs["kill_resume/uninterrupted"] = runs_dir / "kill_resume_uninterrupted"
        commands.append({"run": "kill_resume/uninterrupted", "out": str(outs["kill_resume/uninterrupted"]),
                         "args": kill_resume_flags(fetch, outs["kill_resume/uninterrupted"]), "expect_rc": 0})  # fmt: skip
        out = outs["kill_resume/faulted"] = runs_dir / "kill_resume_faulted"
        args = kill_resume_flags(fetch, out)
        for i, point in enumerate((*FAULTS, None)):
            commands.append({
                "run": "kill_resume/faulted", "out": str(out), "step": point or "to the end",
                "args": args if i == 0 else [*args, "--resume=true"],
                "env": {CRASH_ENV: point} if point else {}, "forked": True,
                "expect_rc": CRASH_RC if point else 0,
            })  # fmt: skip
    if "own_loop" in only:
        outs["own_loop"] = runs_dir / "own_loop"
        commands.append({"run": "own_loop", "out": str(outs["own_loop"]), "example": str(examples / "own_loop.py"),
                         "args": own_loop_argv(lowdim, outs["own_loop"]), "expect_rc": 0})  # fmt: skip
    plan: dict[str, Any] = {"src": str(src), "commands": commands}
    if "strategies" in only:
        tmpl_out = str(runs_dir / "strategy_{sampler}")
        plan["strategies"] = {"out": tmpl_out, "args": strategy_flags(fetch, Path(tmpl_out))}

    child: dict[str, Any] = {}
    if commands or plan.get("strategies"):
        (runs_dir / "plan.json").write_text(json.dumps(plan, indent=1))
        print(f"runs in one child interpreter (lerobot_anchors from --src={a.src}):", flush=True)
        t0 = time.monotonic()
        res = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--_child", str(runs_dir / "plan.json")],
                             env=child_env(src), cwd=runs_dir, stderr=subprocess.PIPE, text=True)  # fmt: skip
        timing["child_s"] = round(time.monotonic() - t0, 1)
        if res.returncode != 0 or not (runs_dir / "result.json").is_file():
            sys.exit(f"digests: the child exited {res.returncode}:\n{res.stderr[-4000:]}")
        child = _read(runs_dir / "result.json")
        for p in child["planned"]:
            outs.setdefault(p["run"], Path(p["out"]))
    ddp: dict[str, Any] = {}
    if "ddp" in only:
        out = outs["ddp"] = runs_dir / "ddp"
        imports = runs_dir / "imports"
        imports.mkdir()
        driver = runs_dir / "ddp_driver.py"
        driver.write_text(DDP_DRIVER)
        s = _support()
        cmd = [str(Path(sys.executable).parent / "torchrun"), "--standalone", "--nproc_per_node=2", str(driver),
               *s.fetch_run_flags(fetch, n_tasks=2, steps=4), f"--output_dir={out}"]  # fmt: skip
        print("ddp: torchrun --nproc_per_node=2 ...", flush=True)
        t0 = time.monotonic()
        res = subprocess.run(cmd, env=child_env(src, DIGESTS_SRC=str(src), DIGESTS_IMPORTS=str(imports)),
                             cwd=runs_dir, capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S)  # fmt: skip
        timing["ddp_s"] = round(time.monotonic() - t0, 1)
        ranks = sorted(imports.glob("ddp_rank*.json"))
        ddp = {"rc": res.returncode, "ok": res.returncode == 0,
               "imports_from_src": len(ranks) == 2 and all(_read(p) is True for p in ranks)}  # fmt: skip
        if not ddp["imports_from_src"]:
            sys.exit(
                f"digests: the DDP ranks did not import lerobot_anchors from --src:\n{res.stderr[-4000:]}"
            )
        if res.returncode != 0:
            ddp["stderr_tail"] = res.stderr[-3000:]
        print(f"  ddp{'':29s} {'':10s} rc={res.returncode} {'ok' if ddp['ok'] else 'UNEXPECTED'} "
              f"{timing['ddp_s']:6.1f} s", flush=True)  # fmt: skip

    roots = tuple(
        {
            str(work),
            str(REPO_ROOT),
            str(src),
            str(examples),
            *([str(Path.home())] if len(str(Path.home())) > 1 else []),
        }
    )
    runs: dict[str, Any] = {}
    for name, out in sorted(outs.items()):
        weights = None
        if name == "own_loop":
            found = sorted((out / "checkpoints").glob("task_*/pretrained_model/model.safetensors"))
            weights = found[-1] if found else out / "missing"
        runs[name] = run_digests(out, roots, weights)
        cmds = [c for c in child.get("commands", []) if c["run"] == name]
        if name == "ddp":
            runs[name]["exit_ok"] = ddp.get("ok", False)
        elif cmds:
            runs[name]["exit_ok"] = all(c["ok"] for c in cmds)
    timing["total_s"] = round(time.monotonic() - t_start, 1)
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)  # every child waited for: the runs' CPU
    timing["children_cpu_s"] = round(usage.ru_utime + usage.ru_stime, 1)
    failed = {c["run"]: c.get("stderr_tail", "") for c in child.get("commands", []) if not c["ok"]}
    if ddp and not ddp["ok"]:
        failed["ddp"] = ddp.get("stderr_tail", "")
    return {
        "script": "benchmarks/digests.py",
        "src": _label(src, "<src>"),
        "examples": _label(examples, "<examples>"),
        "imports_from_src": bool(child.get("imports_from_src", True))
        and bool(ddp.get("imports_from_src", True)),
        "context": {"python": sys.version.split()[0], **child.get("versions", {})},
        "strategies": child.get("strategies", []),
        "strategies_from": child.get("strategies_from", ""),
        "datasets": datasets,
        "runs": runs,
        "failed": {k: _scrub_text(v, roots) for k, v in failed.items()},
        "timing": timing,
    }


def _scrub_text(text: str, roots: tuple[str, ...]) -> str:
    for r in sorted(roots, key=len, reverse=True):
        if r:
            text = text.replace(r, "<path>")
    return text


def _short(v: Any) -> str:
    """A table cell: a digest's first 8 hex digits, ``n:<digest of them>`` for a group, or values."""
    if v is None:
        return "-"
    if isinstance(v, dict) and isinstance(v.get("sha256"), str) and len(v) <= 2:  # one manifest
        return v["sha256"][:8] + ("*" if "canonical_without" in v else "")
    if isinstance(v, dict):
        if not v:
            return "-"
        if all(isinstance(x, dict) and "sha256" in x for x in v.values()):
            return f"{len(v)}:{sha256_bytes(canonical(v))[:8]}"
        if all(isinstance(x, (int, float)) or x is None for x in v.values()):
            return ",".join("-" if x is None else f"{x:.3g}" for x in v.values())
        return f"{len(v)}:{sha256_bytes(canonical(v))[:8]}"
    return str(v)[:8]


def print_table(report: dict[str, Any]) -> None:
    cols = ("manifests", "replay_counts", "success_matrix", "loss_matrix", "weights", "anchor_concentration")
    heads = ("run", "exit", "manifests", "replay", "success", "loss", "weights", "concentration")
    rows = [heads]
    for name, d in report["runs"].items():
        rows.append((name, "ok" if d.get("exit_ok", True) else "FAIL", *(_short(d.get(c)) for c in cols)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(heads))]
    for r in rows:
        print("  ".join(x.ljust(w) for x, w in zip(r, widths)).rstrip())
    kr = report["runs"]
    a, b = kr.get("kill_resume/uninterrupted"), kr.get("kill_resume/faulted")
    if a and b:
        same = all(a.get(k) == b.get(k) for k in ("manifests", "success_matrix", "loss_matrix", "weights"))
        print(f"kill/resume: the faulted run {'equals' if same else 'DIFFERS FROM'} the uninterrupted one")


def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, dict) and not ("sha256" in obj and len(obj) <= 2):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}/{k}" if prefix else str(k)))
        return out
    return {prefix: obj}


def compare(a_file: Path, b_file: Path) -> int:
    """Print the digests that differ between two reports; 1 when any does."""
    a, b = _read(a_file), _read(b_file)
    fa, fb = (
        flatten({"runs": a["runs"], "datasets": a["datasets"]}),
        flatten({"runs": b["runs"], "datasets": b["datasets"]}),
    )
    diffs = [k for k in sorted(set(fa) | set(fb)) if fa.get(k, "<absent>") != fb.get(k, "<absent>")]
    print(f"A: {a_file.name} (src {a['src']}), B: {b_file.name} (src {b['src']})")
    if a.get("context") != b.get("context"):
        print(f"note: different environments: A {a.get('context')} / B {b.get('context')}")
    if a.get("strategies") != b.get("strategies"):
        print(f"note: strategies A {a.get('strategies')} / B {b.get('strategies')}")
    for k in diffs:
        va, vb = fa.get(k, "<absent>"), fb.get(k, "<absent>")
        print(f"DIFFERS {k}: A={_short(va)} B={_short(vb)}")
    print(
        f"{len(diffs)} of {len(set(fa) | set(fb))} digests differ"
        if diffs
        else f"all {len(fa)} digests equal"
    )
    return 1 if diffs else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--src", default=str(REPO_ROOT / "src"), help="the tree's src/ folder (default: this repo's)"
    )
    p.add_argument("--examples", default=str(REPO_ROOT / "examples"), help="the tree's examples/ folder")
    p.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "lerobot-anchors-digests"),
                   help="datasets (built once, reused) and run outputs")  # fmt: skip
    p.add_argument("--tag", default=None, help="run folder name under <work>/runs (default: --out's stem)")
    p.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(GROUPS)}")
    p.add_argument("--out", default=None, help="write the digests as JSON here")
    p.add_argument("--compare", nargs=2, metavar=("A.json", "B.json"), help="print the digests that differ")
    p.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a._child:
        return child_main(Path(a._child))
    if a.compare:
        return compare(Path(a.compare[0]), Path(a.compare[1]))
    report = run_all(a)
    print_table(report)
    print(f"src: {report['src']} (--src={a.src}); imports from --src checked: {report['imports_from_src']}; "
          f"{report['timing']['total_s']} s wall, {report['timing']['children_cpu_s']} s CPU in child processes")  # fmt: skip
    if a.out:
        text = json.dumps(report, indent=1)
        for r in (str(Path(a.work).resolve()), str(REPO_ROOT), str(Path.home())):
            assert r not in text, f"an absolute path ({r}) in the report"
        Path(a.out).write_text(text + "\n")
        print(f"wrote {a.out}")
    if report["failed"]:
        print(f"runs that did not exit as expected: {', '.join(report['failed'])}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
