"""One home for what the tests share: the environment, the tiny policy and run flags, the tiny datasets,
and the two ways of running a console script — in this process (``run_main``, the integration tier) or as
a real process (``run_cli``, the e2e tier only).

Why in-process: a console script started as a process re-imports LeRobot's training stack (~30 s of CPU
on LeRobot 0.7.1 with the extras) to train a tiny policy for a few steps; the suite used to spend most of
its time on those imports. ``run_main`` calls the same ``main()`` the console script calls, with
``sys.argv``, the environment, the working directory and the logging handlers set for the call and put
back afterwards, and returns what a process would have: the exit code, stdout and stderr.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import io
import logging
import os
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

# --------------------------------------------------------------------------------------------------------
# The environment of every test and of every process a test starts.
# --------------------------------------------------------------------------------------------------------
TEST_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "HF_HUB_OFFLINE": "1",
    "WANDB_MODE": "disabled",
    "MUJOCO_GL": "egl",
    # Mesa's software rasteriser (llvmpipe, behind MUJOCO_GL=egl here) renders without worker threads. With
    # its threads, a forked child (run_forked) of a test process that had rendered hangs at its first
    # render: the threads the parent's EGL display waits for do not exist in the child (LeRobot 0.7's env
    # wrapper renders at every reset, so any run with --env.* does). The pixels are the same.
    "LP_NUM_THREADS": "0",
}


def cli_env(**overrides: str | None) -> dict[str, str]:
    """The environment for a console script (a process, or ``run_main``): ``os.environ`` plus
    ``TEST_ENV``, then ``overrides`` (``None`` removes a variable)."""
    env = {**os.environ, **TEST_ENV}
    for key, value in overrides.items():
        if value is None:
            env.pop(key, None)
        else:
            env[key] = value
    return env


def _tracking_off() -> list[str]:
    """LeRobot 0.7 turns trackio on by default (a local DB under ~/.cache); the tests keep it off."""
    from lerobot_anchors.compat import tracking_flag_prefix

    return ["--trackio.enable=false"] if tracking_flag_prefix() == "trackio" else []


TRACKING_OFF = _tracking_off()

# A DiffusionPolicy small enough for CPU tests (~30k parameters), as CLI flags.
TINY_POLICY = [
    "--policy.type=diffusion",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.horizon=8",
    "--policy.n_action_steps=4",
    "--policy.drop_n_last_frames=3",
    "--policy.down_dims=[16,32]",
    "--policy.diffusion_step_embed_dim=16",
    "--policy.num_inference_steps=4",
    "--policy.noise_scheduler_type=DDIM",
    *TRACKING_OFF,
]
TINY_TASKS = ["reach the left target", "reach the right target", "reach the far target"]
# LeRobot's ACT, small enough for CPU tests: a policy type with no built-in adapter (the third-party
# adapter and the adapter-refusal tests), as CLI flags.
TINY_ACT = [
    "--policy.type=act",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.chunk_size=4",
    "--policy.n_action_steps=4",
    "--policy.dim_model=16",
    "--policy.n_heads=2",
    "--policy.dim_feedforward=32",
    "--policy.n_encoder_layers=1",
    "--policy.n_decoder_layers=1",
    "--policy.use_vae=false",
    *TRACKING_OFF,
]
FETCH_SHORT = ["push_left", "push_right", "push_far"]


def tiny_base_flags(
    dataset: tuple[str, Path], *, tasks: list[str] | None = None, eval_enable: bool = False
) -> list[str]:
    """The dataset, the tiny policy, the tasks (default the first two of ``TINY_TASKS``) and evaluation:
    what every tiny run's flags start with (:func:`tiny_run_flags` and the tests' own variants add the rest)."""
    repo_id, root = dataset
    tasks = list(TINY_TASKS[:2] if tasks is None else tasks)
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_POLICY,
        f"--continual.tasks=[{','.join(tasks)}]",
        f"--continual.eval.enable={'true' if eval_enable else 'false'}",
    ]


def tiny_run_flags(
    dataset: tuple[str, Path],
    out: Path,
    *,
    tasks: list[str] | None = None,
    sampler: str = "random",
    steps: int = 4,
    batch_size: int = 8,
    seed: int = 7,
    eval_enable: bool = False,
    extra: list[str] | tuple[str, ...] = (),
) -> list[str]:
    """The flags of a tiny continual run on a tiny dataset: the one place they are spelled out."""
    return [
        *tiny_base_flags(dataset, tasks=tasks, eval_enable=eval_enable),
        f"--continual.sampler={sampler}",
        f"--continual.steps_per_task={steps}",
        f"--batch_size={batch_size}",
        "--log_freq=0",
        f"--seed={seed}",
        f"--output_dir={out}",
        *extra,
    ]


# --------------------------------------------------------------------------------------------------------
# Tiny datasets
# --------------------------------------------------------------------------------------------------------
def make_lowdim_dataset(
    root: Path,
    repo_id: str = "local/tiny",
    tasks=TINY_TASKS,
    episodes_per_task: int = 4,
    length: int = 30,
    seed=0,
    nan_at: tuple[int, int] | None = None,
):
    """A real LeRobot v3 dataset: state (4), env state (6), action (2); each task pushes the action one way.

    ``nan_at=(episode, frame)`` puts a NaN into that frame's ``observation.state`` (bad-input tests).
    """
    from lerobot.datasets import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (6,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    directions = {
        t: np.array([np.cos(a), np.sin(a)], np.float32)
        for t, a in zip(tasks, np.linspace(0, np.pi, len(tasks)))
    }
    for ep in range(episodes_per_task * len(tasks)):
        task = tasks[ep % len(tasks)]
        pos = rng.normal(size=2).astype(np.float32) * 0.1
        for frame in range(length):
            act = directions[task] * 0.1 + rng.normal(size=2).astype(np.float32) * 0.01
            state = np.concatenate([pos, act]).astype(np.float32)
            if nan_at == (ep, frame):
                state[1] = np.nan
            ds.add_frame(
                {
                    "observation.state": state,
                    "observation.environment_state": np.concatenate([pos, -pos, [0.0, 1.0]]).astype(
                        np.float32
                    ),
                    "action": act,
                    "task": task,
                }
            )
            pos = pos + act
        ds.save_episode()
    ds.finalize()
    return ds


# --------------------------------------------------------------------------------------------------------
# Console scripts: in-process (integration) and as processes (e2e)
# --------------------------------------------------------------------------------------------------------
CONSOLE_SCRIPTS: dict[str, str] = {
    "lerobot-continual-train": "lerobot_anchors.cli.train:main",
    "lerobot-anchors-generate": "lerobot_anchors.cli.generate:main",
    "lerobot-anchors-buffer": "lerobot_anchors.cli.buffer:main",
    "lerobot-anchors-forecast": "lerobot_anchors.cli.forecast:main",
    "lerobot-anchors-tasks": "lerobot_anchors.cli.tasks:main",
    "lerobot-train": "lerobot.scripts.lerobot_train:main",
    "lerobot-eval": "lerobot.scripts.lerobot_eval:main",
}


@dataclasses.dataclass
class CliResult:
    """What a console script left behind: ``subprocess.CompletedProcess``'s fields that tests read."""

    returncode: int
    stdout: str
    stderr: str
    args: list[str] = dataclasses.field(default_factory=list)


def _exit_code(code) -> int:
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr)  # sys.exit("message"): Python prints it and exits 1
    return 1


@contextlib.contextmanager
def _environment(env: Mapping[str, str] | None) -> Iterator[None]:
    if env is None:
        yield
        return
    saved = dict(os.environ)
    os.environ.clear()
    os.environ.update(env)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


@contextlib.contextmanager
def _logging_restored() -> Iterator[None]:
    """``init_logging()`` replaces the root logger's handlers with ones bound to the (captured) stderr of
    the call; put the test's handlers and level back."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    disabled = logging.root.manager.disable
    try:
        yield
    finally:
        for h in list(root.handlers):
            if h not in handlers:
                root.removeHandler(h)
        for h in handlers:
            if h not in root.handlers:
                root.addHandler(h)
        root.setLevel(level)
        logging.disable(disabled)


@contextlib.contextmanager
def _process_state_restored() -> Iterator[None]:
    """What a process would have dropped at its exit: the ``lerobot-train`` override (the plugin swaps
    ``lerobot_train.train`` for the continual entry point) and accelerate's process-wide state."""
    train_module = sys.modules.get("lerobot.scripts.lerobot_train")
    saved_train = getattr(train_module, "train", None)
    try:
        yield
    finally:
        if train_module is not None and saved_train is not None:
            train_module.train = saved_train
        try:
            from accelerate.state import AcceleratorState, GradientState, PartialState
        except ImportError:  # pragma: no cover - accelerate is a LeRobot dependency
            pass
        else:
            AcceleratorState._reset_state(reset_partial_state=True)
            GradientState._reset_state()
            PartialState._reset_state()


def _resolve(target: str):
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def run_main(
    name: str,
    *args: str,
    env: Mapping[str, str] | None = None,
    cwd: str | os.PathLike[str] | None = None,
) -> CliResult:
    """Run console script ``name``'s ``main()`` in this process as ``name args...`` would run.

    ``sys.argv``, ``os.environ`` (when ``env`` is given: the whole environment, as for a process), the
    working directory, logging and the signal handlers are set for the call and restored after it;
    ``SystemExit`` becomes the exit code and stdout/stderr are captured. An exception a real process would
    print as a traceback is re-raised (a test wants to see it).
    """
    import signal

    main = _resolve(CONSOLE_SCRIPTS[name])
    if name == "lerobot-train":
        main = _with_plugin_override(main)  # group A: see _with_plugin_override
    argv = [name, *map(str, args)]
    out, err = io.StringIO(), io.StringIO()
    saved_argv, saved_cwd = sys.argv, os.getcwd()
    saved_signals = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    code = 0
    with _environment(env), _logging_restored(), _process_state_restored():
        sys.argv = list(argv)
        if cwd is not None:
            os.chdir(cwd)
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    code = _exit_code(main())
                except SystemExit as exc:
                    code = _exit_code(exc.code)
        finally:
            sys.argv = saved_argv
            os.chdir(saved_cwd)
            for s, h in saved_signals.items():
                signal.signal(s, h)
    return CliResult(code, out.getvalue(), err.getvalue(), argv)


def console_script(name: str) -> Path:
    """The installed console script ``name`` of the interpreter running the tests (its venv's bin/)."""
    import pytest

    path = Path(sys.executable).parent / name
    if not path.exists():
        pytest.skip(f"console script {name} is not installed next to {sys.executable}")
    return path


def run_cli(name: str, *args: str, env: dict[str, str] | None = None, timeout: float = 300, cwd=None):
    """Run console script ``name`` as a process (e2e tier only); returns the ``CompletedProcess``."""
    import subprocess

    return subprocess.run(
        [str(console_script(name)), *args],
        env=env or cli_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )


def assert_clean_error(code: int, err: str, expected_code: int, *needles: str) -> str:
    """A CLI refused cleanly: exit code, no traceback, and one ``<prog>: ...`` line naming every needle.

    Returns that line.
    """
    assert code == expected_code, f"exit {code}, expected {expected_code}; stderr:\n{err[-3000:]}"
    assert "Traceback" not in err, err[-3000:]
    lines = [line for line in err.splitlines() if line.startswith("lerobot-")]
    assert len(lines) == 1, f"expected one error line, got {lines!r}; stderr:\n{err[-3000:]}"
    for needle in needles:
        assert needle in lines[0], f"{needle!r} not in the error line {lines[0]!r}"
    return lines[0]


def tree_listing(root: Path) -> list[str]:
    """Every path under ``root`` (relative, sorted, hidden ones included): to assert nothing was written."""
    return sorted(str(p.relative_to(root)) for p in Path(root).rglob("*"))


# --------------------------------------------------------------------------------------------------------
# Built once per session: datasets and tiny runs many tests read (the ``session_cache`` fixture)
# --------------------------------------------------------------------------------------------------------
class SessionCache:
    """``get(key, build)``: ``build(directory)`` runs once per ``key`` in this session, in a fresh folder;
    every later ``get`` of the same key returns the folder (and what ``build`` returned) without building.

    The key is what makes two builds the same (the generator's or the run's arguments): tests that need the
    same dataset or the same tiny run share one instead of each paying for their own. A build that raised
    is not cached (the next ``get`` raises again by rebuilding).
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._done: dict[str, tuple[Path, object]] = {}

    def get(self, key, build) -> tuple[Path, object]:
        k = repr(key)
        if k not in self._done:
            import hashlib

            folder = self.root / hashlib.sha1(k.encode()).hexdigest()[:12]
            if folder.exists():
                import shutil

                shutil.rmtree(folder)
            folder.mkdir(parents=True)
            value = build(folder)
            self._done[k] = (folder, value)
        return self._done[k]


def run_forked(
    name: str,
    *args: str,
    env: Mapping[str, str] | None = None,
    cwd: str | os.PathLike[str] | None = None,
    timeout: float = 900,
    before=None,
) -> CliResult:
    """Run console script ``name``'s ``main()`` in a forked child of this process: a real process (it
    can be killed, crash with ``os._exit``, take real signals) that starts no interpreter and imports
    nothing, because it inherits this process's imports.

    For kill/resume tests at the integration tier: the fault hooks of ``lerobot_anchors.train.state``
    read their environment variables at call time, so they work in the child. ``before`` (optional) runs
    in the child before ``main()`` (e.g. to point an already imported library at a test endpoint).
    The return code is the child's exit status, or ``-signal`` when a signal ended it (as ``subprocess``).
    """
    import signal
    import tempfile
    import time
    import traceback

    main = _resolve(CONSOLE_SCRIPTS[name])
    if name == "lerobot-train":
        main = _with_plugin_override(main)  # group A: see _with_plugin_override
    argv = [name, *map(str, args)]
    out_f, err_f = tempfile.TemporaryFile(), tempfile.TemporaryFile()
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        code = 1
        try:
            os.dup2(out_f.fileno(), 1)
            os.dup2(err_f.fileno(), 2)
            sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
            sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
            root = logging.getLogger()
            for h in list(root.handlers):  # the test's handlers write to the parent's capture
                root.removeHandler(h)
            for s in (signal.SIGTERM, signal.SIGINT):
                signal.signal(s, signal.SIG_DFL)
            if env is not None:
                os.environ.clear()
                os.environ.update(env)
            if cwd is not None:
                os.chdir(cwd)
            sys.argv = list(argv)
            if before is not None:
                before()
            try:
                code = _exit_code(main())
            except SystemExit as exc:
                code = _exit_code(exc.code)
        except BaseException:  # noqa: BLE001 - a traceback on stderr, as a process would print
            traceback.print_exc()
            code = 1
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code)
    deadline = time.monotonic() + timeout
    status = None
    while status is None:
        done, st = os.waitpid(pid, os.WNOHANG)
        if done:
            status = st
        elif time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            raise TimeoutError(f"{' '.join(argv)[:300]} did not finish in {timeout} s")
        else:
            time.sleep(0.05)
    code = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)

    def _read(f) -> str:
        f.seek(0)
        text = f.read().decode(errors="replace")
        f.close()
        return text

    return CliResult(code, _read(out_f), _read(err_f), argv)


# --------------------------------------------------------------------------------------------------------
# Group A (issue 21: CLI / bad-input / env tests) additions
# --------------------------------------------------------------------------------------------------------
def _with_plugin_override(main):
    """``lerobot-train``'s ``main`` as a fresh process would run it: the plugin swaps ``lerobot_train.train``
    for the continual entry point when ``register_third_party_plugins()`` first imports
    ``lerobot_policy_anchors``. In a process that imported it already (an earlier ``run_main``), that import
    is a no-op and ``--continual.*`` would reach stock LeRobot's parser; install the override here instead,
    with ``sys.argv`` already set (``run_main``/``run_forked`` call this after setting it)."""

    def wrapped():
        if "lerobot_policy_anchors" in sys.modules:
            from lerobot_anchors.train.override import install_train_override

            install_train_override()
        return main()

    return wrapped


def run_python(code: str, *, env: Mapping[str, str] | None = None, timeout: float = 300):
    """``python -c code`` in a fresh interpreter (e2e tier only: import-lightness and plugin-discovery
    checks that need a process whose ``sys.modules`` this test session has not filled)."""
    import subprocess

    return subprocess.run(
        [sys.executable, "-c", code],
        env=dict(env) if env is not None else cli_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@contextlib.contextmanager
def logging_disabled(level: int = logging.INFO) -> Iterator[None]:
    """Drop log records at ``level`` and below for the block (draccus logs every field it parses at DEBUG:
    seconds per in-process CLI call); the previous ``logging.disable`` level is restored after."""
    previous = logging.root.manager.disable
    logging.disable(level)
    try:
        yield
    finally:
        logging.disable(previous)


def parse_continual_config(args: list[str]):
    """The continual pipeline config as ``lerobot-continual-train`` would parse these flags (no run)."""
    import draccus
    import lerobot.envs  # noqa: F401 - registers --env.type choices
    import lerobot.policies  # noqa: F401 - registers --policy.type choices

    from lerobot_anchors.plugin import register_envs
    from lerobot_anchors.train.pipeline_config import ContinualTrainPipelineConfig

    register_envs()
    return draccus.parse(ContinualTrainPipelineConfig, args=args)


def lowdim_dataset(cache: SessionCache, repo_id: str, **kwargs) -> tuple[str, Path]:
    """``make_lowdim_dataset(root, repo_id, **kwargs)`` built once per session per arguments (through the
    ``session_cache`` fixture). Read it; never write into it (copy it first)."""

    def build(folder: Path) -> None:
        make_lowdim_dataset(folder / "ds", repo_id, **kwargs)

    folder, _ = cache.get(("make_lowdim_dataset", repo_id, sorted(kwargs.items())), build)
    return repo_id, folder / "ds"


def generated_dataset(
    cache: SessionCache,
    suite: str,
    tasks: list[str] | tuple[str, ...],
    *,
    episodes_per_task: int,
    repo_id: str,
    seed: int = 0,
    vocabulary: list[str] | tuple[str, ...] | None = None,
    suite_options: Mapping | None = None,
    **generate_kwargs,
):
    """``generate_dataset`` (the scripted experts) run once per session per arguments: returns
    ``(root, report)``. ``vocabulary`` is the suite's task list (default ``tasks``), ``suite_options`` its
    other options (``obs_type``, ``render_size``, ...), ``generate_kwargs`` go to ``generate_dataset``
    (``hold_steps``, ``video``, ...). Read it; never write into it (copy it first)."""
    vocabulary = list(tasks if vocabulary is None else vocabulary)
    options = dict(suite_options or {})
    key = (
        "generate_dataset",
        suite,
        list(tasks),
        vocabulary,
        sorted(options.items()),
        episodes_per_task,
        repo_id,
        seed,
        sorted(generate_kwargs.items()),
    )

    def build(folder: Path):
        from lerobot_anchors.data.generate import generate_dataset
        from lerobot_anchors.envs.common import make_suite

        return generate_dataset(
            make_suite(suite, tasks=vocabulary, **options),
            list(tasks),
            episodes_per_task=episodes_per_task,
            repo_id=repo_id,
            root=folder / "ds",
            seed=seed,
            progress=False,
            **generate_kwargs,
        )

    folder, report = cache.get(key, build)
    return folder / "ds", report


def generated_by_cli(cache: SessionCache, *args: str) -> tuple[Path, CliResult]:
    """``lerobot-anchors-generate args... --root=<fresh folder>`` in-process, once per session per ``args``:
    returns ``(root, result)``. For tests of the CLI's own output (e.g. ``--video=true``); read only."""
    folder, result = cache.get(
        ("lerobot-anchors-generate", list(args)),
        lambda d: run_main("lerobot-anchors-generate", *args, f"--root={d / 'ds'}"),
    )
    return folder / "ds", result


# --------------------------------------------------------------------------------------------------------
# Group B (issue 21: trainer-run tests) additions: tiny continual runs trained once per session
# --------------------------------------------------------------------------------------------------------
FETCH_TASKS = ["push the block to the left", "push the block to the right", "push the block away from the robot"]


def read_json(path: Path):
    """A JSON artifact of a run."""
    import json

    return json.loads(Path(path).read_text())


def task_dirs(out: Path) -> list[Path]:
    """A run's per-task result folders (``<out>/continual/tasks/NN_*``), in task order."""
    return sorted((Path(out) / "continual" / "tasks").iterdir())


def fetch_run_flags(
    dataset: tuple[str, Path],
    *,
    sampler: str = "anchor",
    n_tasks: int = 3,
    steps: int = 6,
    extra: list[str] | tuple[str, ...] = (),
) -> list[str]:
    """The flags (no ``--output_dir``) of a tiny continual run on the ``fetch_dataset`` fixture with the
    fetch_goals env: its first ``n_tasks`` tasks, 2 evaluation episodes per task unless ``extra`` turns
    evaluation off, a 30 % buffer, ``k=3`` mining."""
    repo_id, root = dataset
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_POLICY,
        "--env.type=fetch_goals",
        f"--env.task={','.join(FETCH_SHORT)}",
        f"--continual.sampler={sampler}",
        f"--continual.tasks=[{','.join(FETCH_TASKS[:n_tasks])}]",
        f"--continual.steps_per_task={steps}",
        "--continual.eval.n_episodes=2",
        "--continual.eval.batch_size=2",
        "--continual.buffer.budget=0.3",
        "--continual.miner.k=3",
        "--batch_size=8",
        "--log_freq=0",
        "--seed=7",
        *extra,
    ]


def continual_run(
    cache: SessionCache, args: list[str] | tuple[str, ...], *, script: str = "lerobot-continual-train"
) -> tuple[Path, CliResult]:
    """``script args... --output_dir=<fresh folder>`` in this process (``run_main``), trained once per
    session per ``(script, args)``: returns ``(output dir, result)``. A run that exits non-zero raises (with
    its stderr) and is not cached. Many tests assert on one run's artifacts: read them, never write into
    the folder (copy it first, e.g. for a resume)."""

    def build(folder: Path) -> CliResult:
        res = run_main(script, *args, f"--output_dir={folder / 'run'}")
        if res.returncode != 0:
            raise AssertionError(f"{script} exited {res.returncode}; stderr:\n{res.stderr[-4000:]}")
        return res

    folder, result = cache.get((script, list(args)), build)
    return folder / "run", result


def anchor_tiny_run_flags(dataset: tuple[str, Path], sampler: str = "anchor") -> list[str]:
    """The flags (no ``--output_dir``) of the tiny two-task AnchorER run on ``tiny_dataset`` that the
    forecast, concentration and own-loop tests read: evaluation off, the independent-concentration
    mining pass on (its ``independent_mining.json`` and ``buffer_stats.json``), 4 steps a task."""
    return [
        *tiny_base_flags(dataset),
        f"--continual.sampler={sampler}",
        "--continual.steps_per_task=4",
        "--continual.buffer.budget=0.3",
        "--continual.miner.k=3",
        *([] if sampler == "anchor" else ["--continual.miner.measure_concentration=true"]),
        "--batch_size=8",
        "--log_freq=0",
        "--seed=7",
        "--continual.miner.independent_concentration=true",
    ]


def anchor_tiny_run(cache: SessionCache, dataset: tuple[str, Path]) -> Path:
    """The output dir of :func:`anchor_tiny_run_flags`'s run, trained once per session (read only)."""
    return continual_run(cache, anchor_tiny_run_flags(dataset))[0]


@contextlib.contextmanager
def draccus_help_cached() -> Iterator[None]:
    """Memoise draccus' per-field help lookup for the block. Every draccus parse builds an argparse parser
    whose help text draccus reads from each config class's source (``inspect.getsource`` + a line scan per
    field); its own LRU cache holds 100 classes and LeRobot's train config has ~120, so every in-process
    parse re-reads them all (seconds per CLI call). The lookup is a pure function of (class, field): the
    parsed config and the help text are unchanged. The memo outlives the block (later blocks reuse it)."""
    global _DRACCUS_DOCSTRING_MEMO
    from draccus.wrappers import docstring

    original = docstring.get_attribute_docstring
    if original is _DRACCUS_DOCSTRING_MEMO:  # nested: already memoised
        yield
        return
    if _DRACCUS_DOCSTRING_MEMO is None or _DRACCUS_DOCSTRING_MEMO.__wrapped__ is not original:
        import functools

        _DRACCUS_DOCSTRING_MEMO = functools.cache(original)
    docstring.get_attribute_docstring = _DRACCUS_DOCSTRING_MEMO
    try:
        yield
    finally:
        docstring.get_attribute_docstring = original


_DRACCUS_DOCSTRING_MEMO = None


def fetch_anchor_run(cache: SessionCache, dataset: tuple[str, Path]) -> Path:
    """The output dir of the three-task AnchorER run with evaluation on ``fetch_dataset``, through
    ``lerobot-train --continual.*`` in this process, trained once per session (tests/test_trainer_e2e.py
    asserts on its artifacts, tests/test_buffer_reuse.py exports its buffer). Read only."""
    return continual_run(cache, fetch_run_flags(dataset), script="lerobot-train")[0]


def glfw_without_probe() -> None:
    """Point pyglfw at its bundled library (``PYGLFW_LIBRARY``) unless the user chose one.

    Importing ``glfw`` (gymnasium's MuJoCo renderer, MetaWorld and gymnasium-robotics import it) otherwise
    starts a ``python -c`` process per candidate library to read its version: a process in whatever unit
    test first touches MuJoCo, which the unit-tier guard refuses. When the bundled library is the only
    candidate (the pip wheel's case) this loads the same library without the probe."""
    if os.environ.get("PYGLFW_LIBRARY") or "glfw" in sys.modules or sys.platform != "linux":
        return
    import importlib.util

    spec = importlib.util.find_spec("glfw")
    if spec is None or spec.origin is None:
        return
    variant = os.environ.get("PYGLFW_LIBRARY_VARIANT", "").lower() or (
        "wayland" if os.environ.get("XDG_SESSION_TYPE") == "wayland" else "x11"
    )
    library = Path(spec.origin).parent / variant / "libglfw.so"
    if library.is_file():
        os.environ["PYGLFW_LIBRARY"] = str(library)
