"""Which ``mujoco`` versions run *stock* gymnasium-robotics 1.4.2 and MetaWorld 3.0.0 (the table in
``docs/suites.md``), and whether our fixes in ``lerobot_anchors/envs/sim_fixes.py`` are still needed.

::

    python benchmarks/measure_mujoco_range.py [--venv=/tmp/lerobot-anchors-mujoco-range] \
        [--versions=3.3.7,3.10.0,3.11.0,3.12.0,3.16.0,3.17.0,4.1.0]

Builds (or reuses) a scratch virtualenv *outside the repository* holding only gymnasium-robotics 1.4.2 and
MetaWorld 3.0.0, then, for each MuJoCo version, removes every ``mujoco*`` distribution (the 4.x wheels split
into ``mujoco``/``mujoco-core``/``mujoco-studio``; a leftover ``mujoco-core`` breaks an older ``mujoco``),
installs that version and runs a probe in a fresh interpreter:

* ``fetch stock``: ``gym.make("FetchPickAndPlace-v4")``, reset, 10 steps, with gymnasium-robotics untouched;
* ``metaworld stock``: drawer-open-v3 and door-lock-v3 built, reset and solved by MetaWorld's scripted
  policy, with MetaWorld untouched;
* ``shim == stock``: where the stock joint helpers work, our int-comparing copies read the same qpos/qvel;
* ``fetch digest``: a hash of 10 steps of Fetch observations (with the shims where stock fails): equal
  digests mean bit-identical physics, i.e. the same generated datasets.

It needs network access to PyPI (pip) and takes about 30-90 s per version.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
from pathlib import Path

from tqdm import tqdm

logger = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[1]
SIM_FIXES = REPO / "src" / "lerobot_anchors" / "envs" / "sim_fixes.py"
DEFAULT_VERSIONS = "3.1.6,3.2.7,3.3.7,3.4.0,3.8.1,3.10.0,3.11.0,3.12.0,3.16.0,3.17.0,4.0.1,4.1.0"
MUJOCO_DISTS = ("mujoco", "mujoco-core", "mujoco-studio", "mujoco-studio-wasm")

PROBE = r"""
import hashlib, importlib.util, json, os, pickle, sys, warnings
os.environ.setdefault("MUJOCO_GL", "egl")
import numpy as np
import mujoco
spec = importlib.util.spec_from_file_location("anchors_sim_fixes", sys.argv[1])
fixes = importlib.util.module_from_spec(spec); spec.loader.exec_module(fixes)
out = {"mujoco": mujoco.__version__, "mjNEQDATA": int(mujoco.mjNEQDATA)}

def fetch_run():
    import gymnasium as gym, gymnasium_robotics
    gym.register_envs(gymnasium_robotics)
    env = gym.make("FetchPickAndPlace-v4")
    obs, _ = env.reset(seed=0)
    h = hashlib.sha256(obs["observation"].tobytes())
    for _ in range(10):
        obs, *_ = env.step(np.array([0.5, 0.0, -0.2, 1.0]))
        h.update(obs["observation"].tobytes())
    env.close()
    return h.hexdigest()[:12]

try:
    out["fetch_digest"] = fetch_run(); out["fetch_stock"] = "ok"
except Exception as e:
    out["fetch_stock"] = f"{type(e).__name__} {str(e)[:80]}".strip()
out["joint_helpers_broken"] = fixes.gymnasium_robotics_joint_helpers_broken()
from gymnasium_robotics.utils import mujoco_utils
patched = fixes._patched_mujoco_utils()
if not out["joint_helpers_broken"]:
    import gymnasium as gym
    env = gym.make("FetchPickAndPlace-v4").unwrapped; env.reset(seed=1)
    names = [mujoco.mj_id2name(env.model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(env.model.njnt)]
    out["shim_equals_stock"] = all(
        np.array_equal(getattr(mujoco_utils, f)(env.model, env.data, n), getattr(patched, f)(env.model, env.data, n))
        for n in names for f in ("get_joint_qpos", "get_joint_qvel"))
else:
    for f in ("get_joint_qpos", "get_joint_qvel", "set_joint_qpos", "robot_get_obs"):
        setattr(mujoco_utils, f, getattr(patched, f))
    out["fetch_digest"] = fetch_run()

def metaworld_run():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    from metaworld.policies import ENV_POLICY_MAP
    from metaworld.types import Task
    res = {}
    for name in ("drawer-open-v3", "door-lock-v3"):
        env = ALL_V3_ENVIRONMENTS[name]()
        space = env._random_reset_space
        data = {"env_cls": type(env), "rand_vec": (space.low + space.high) / 2, "partially_observable": True}
        env.set_task(Task(env_name=name, data=pickle.dumps(data)))
        obs, _ = env.reset()
        pol, steps = ENV_POLICY_MAP[name](), None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for t in range(200):
                obs, _, _, _, info = env.step(np.clip(pol.get_action(obs), -1, 1))
                if info["success"]:
                    steps = t + 1; break
        res[name] = steps
        env.close()
    return res

try:
    out["metaworld_expert_steps"] = metaworld_run(); out["metaworld_stock"] = "ok"
except Exception as e:
    out["metaworld_stock"] = f"{type(e).__name__} {str(e)[:80]}".strip()
out["weld_fix_needed"] = fixes.metaworld_weld_fix_needed()
if out["metaworld_stock"] != "ok":
    fixes.patch_metaworld_mocap_welds()
    out["metaworld_expert_steps"] = metaworld_run()
print("PROBE " + json.dumps(out))
"""


def _pip(venv: Path, *args: str) -> None:
    subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "-q", *args], check=True, capture_output=True)


def ensure_venv(venv: Path) -> None:
    """A scratch venv with gymnasium-robotics 1.4.2 and MetaWorld 3.0.0 (never the repository's venv)."""
    if REPO in venv.resolve().parents or venv.resolve() == REPO:
        raise SystemExit(f"--venv={venv} is inside the repository; pick a scratch path, e.g. /tmp/...")
    if not (venv / "bin" / "python").exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        _pip(venv, "install", "gymnasium-robotics==1.4.2", "metaworld==3.0.0")


def probe(venv: Path, version: str) -> dict:
    _pip(venv, "uninstall", "-y", *MUJOCO_DISTS)
    _pip(venv, "install", f"mujoco=={version}")
    run = subprocess.run(
        [str(venv / "bin" / "python"), "-c", PROBE, str(SIM_FIXES)],
        capture_output=True,
        text=True,
        env={"OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "PATH": "/usr/bin:/bin"},
    )
    for line in run.stdout.splitlines():
        if line.startswith("PROBE "):
            return json.loads(line[6:])
    return {"mujoco": version, "fetch_stock": "probe crashed", "error": run.stderr.strip().splitlines()[-1:]}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--venv", type=Path, default=Path("/tmp/lerobot-anchors-mujoco-range"))
    parser.add_argument("--versions", default=DEFAULT_VERSIONS)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO)
    ensure_venv(args.venv)
    rows = [probe(args.venv, v) for v in tqdm(args.versions.split(","), desc="mujoco versions")]
    print(
        "| mujoco | mjNEQDATA | stock Fetch (gymnasium-robotics 1.4.2) | joint shim needed | shim == stock "
        "| stock MetaWorld 3.0.0 | weld fix needed | expert steps drawer-open / door-lock | Fetch digest |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        steps = r.get("metaworld_expert_steps") or {}
        print(
            f"| {r['mujoco']} | {r.get('mjNEQDATA', '-')} | {r.get('fetch_stock')} | "
            f"{r.get('joint_helpers_broken', '-')} | {r.get('shim_equals_stock', '-')} | "
            f"{r.get('metaworld_stock', '-')} | {r.get('weld_fix_needed', '-')} | "
            f"{steps.get('drawer-open-v3', '-')} / {steps.get('door-lock-v3', '-')} | {r.get('fetch_digest', '-')} |"
        )


if __name__ == "__main__":
    main()
