"""Compatibility of the simulated suites: the simulator fixes (``envs/sim_fixes.py``), LeRobot's two
env routes (0.6.1 ``create_envs``, 0.7 ``sim_settings`` + ``envhub``), the optional extras, and the language
embedding through sentence-transformers. Runs against whichever LeRobot and MuJoCo are installed.

Tiers: unit by default; the policy rollout and ``lerobot-train``'s ``main`` are integration; the check that
registering imports no simulator needs a fresh interpreter (e2e)."""

from __future__ import annotations

import base64
import importlib.util
import json
import re
import sys

import numpy as np
import pytest
from support import draccus_help_cached, run_main, run_python

from lerobot_anchors import compat
from lerobot_anchors.envs import conditioning, sim_fixes
from lerobot_anchors.envs.common import make_suite
from lerobot_anchors.envs.extras import MissingExtraError, install_command
from lerobot_anchors.envs.fetch_goals import FetchGoalsEnv, FetchGoalsSuite
from lerobot_anchors.envs.lerobot_env import ENVHUB_DIR
from lerobot_anchors.envs.metaworld_pairs import MetaWorldPairsEnv, MetaWorldPairsSuite

SIM_SETTINGS = compat.make_env_uses_sim_settings()
PAIR = "drawer-open-v3,drawer-close-v3"
JOINTS_XML = """<mujoco><worldbody>
  <body name="a"><joint name="robot0:slide" type="slide"/><geom size="0.1"/>
    <body name="b"><joint name="robot0:hinge" type="hinge"/><geom size="0.1"/></body></body>
  <body name="c"><freejoint name="object0:joint"/><geom size="0.1"/></body>
</worldbody></mujoco>"""

# all-MiniLM-L6-v2 embeddings (float32, little endian) from the hand-written encoder this project used
# before it switched to sentence-transformers (envs/conditioning.py at commit a6a301a).
REFERENCE_B64 = {
    "push the block to the left": (
        "TkGNu5fCEj30P5C9bLgFPViqaLzMOg09UUDUvPXPYzuK2bM8Yxw5PavVhz0C2+w6Z+2pvWwv1Dzk54G8lSWMPbNvg72KhgE9NE4j"
        "PQmqiTy9ll69Ni8svHds3jxcgNs7/RpavYjxVz2k8lG9Pw2/PMFvVzwNrEC91++mvEcag71+b/O8Q0LDPHVp47xLgV87fjhivUiK"
        "Mj1rMVw8ovk/vRDGDT1BrB698VMwPPLEtryz4t28wuarvIVsFr18OPA9rVzlPQrXKryyvSS9FnNOvY8N67yXTiw9hw9jPSCERj2K"
        "eyI98bHrPLHotj38vp05tGZKPYpPGT2yWhY8pa9Iu67JIzztwG69UPAZvfJMED3tt6a97Jk/Pfo++TwVfYS8JId3vIBcAL2/lL89"
        "kHuyvRvXFb0EZaE9deR6O02lNz1WPFu9Gz7SvM80Nb3quI09K5tRveZV2rzOoMa84XtfPcZeej04eji8Uz4qvDtC9zx+tpM8aqWz"
        "PXs/Mzw8ed69i+xQvVqdDb3reAq+QaiSPUCejT3kggo9+sPgvdZLm7zDcCa7DEmovZiLEjwUBJc8mzPWvSJ33LytYqI8I8N1PJEr"
        "yTy3RFM9xkwDvcAvCL5I1zS9e4PEPFpzlD0yJFO9/h0UuXFnzjynvaG9zjJuvWEpGzvi/wq9cjBeu3oruYnGS1A9EzJovEIxIzyC"
        "McQ8tGAzPJbfLbx6TES9OVdQPbuOEr2H5g49IXLMPcqSCb5iYQs7QeoKvdvtmr250fa9s8i0PBMohzy3FwS+QGRQPA+CmLxYY8s8"
        "eKnaO4dxWbxyuYe3+IXvPEP6z7znMP+8VjckvO6vJz3UUhG93V3JvDDZkTwdSiq9AlcpPCOmgT0cGhU9821zvRRzNz0UnyO9P7hg"
        "vZ+sojzhe4K9R4FnvUZI+TzybKU9UNfRPfFLD733g2M8n7UVvUeisDxRY2q8muH4uz5CN7u7xGQ8Fx6DvZBXST2gDhU+aLsNvITX"
        "WTwf5tS7inAHPQTZqbweDkg9KvN6vbvPYDxjWYK9FUhdvXIYrDxFpLW7qamQvZJ1qLwK7OI89NDVPVog7L0Mgj68qdWPvc9AI73Z"
        "NWq9TgOFvfmWELwtswA9CjFbvWTtTL0bp3w9qLkEPITdA71F2DI9Y7gBPY1VabtqZdK9OPI0vR20hD1w5+K7wWkTPRZRhQmWHaK8"
        "hePGO4bgLjwn8we82boWvTh59bzS1qs9xLqAvCsxpDxUeeU9xrUsPCjEtzydnEy96ctsPeQSAz0KQZ49gnSiPRrhZz0gsS+8TxOu"
        "vBjTFb7UW+y8JFv8PJ0j0T2RYDG9chzcPLRxjz2SBdk9XeBTPcsRP73OIkm9CX9zvSmCCb37wJ+8R9CtvCZuRT0daFm9UO61PVzB"
        "fj3txUK9IUN1PL7XTT1OVbO7g9y+PLGIorwko9M8Na6RPZGvjTvgTLC9dyA0vSQkuryyajs9Ule3PZbvEb3VSf07XA1Ou4c3gL37"
        "vck89YjZPDwWRLoAqbU7bY20PMkcTz37Tpe9wfaSPYUc7DxhTd08m93muttt07zAE8W8jOu3PC1eBD5pyRG8a0gvvbwgKDxKnAg9"
        "mtLxvJY9Gr3iDt47Vm+pO82Fqjys15e8jrY4vPW7cL3i5iS8kMqMPLR8wTy3/ca7ewQUvBuCab0Lsym9eyV3vBYKxj0wS1a9jLaB"
        "u7fNe7Lyi5w72I+zvT4rzT2mZL+8FcBgvQfLrz0I97s8NeZyvdZlm7sWCoy9YhmtPEndnT2pG3Y9poOePQ39hztPalc8hoj4vexU"
        "+zyRUb47qJuTPcTBSD3zaJW9tBfIPecRPT02Nj68RtmWvPcRqbmmdcS7sf5wPXbfvrzyVD499iQ2vaXJuj2OAZY78AwnPe3zjDze"
        "rSi96+CFPZRBULykJck8YlMoPeErCzzh6iu7XAPFPPGIHb6eGIg8CAa+vC72Jj1VEn29zGaPvQkHlj0GXja8B26/PWPIIz2dwo49"
        "0Z15vPLDvTw1d0e94W4hvc2qCj2he708BDvJPfaRubzIS6w9"
    ),
    "open the drawer": (
        "+yzCvBFUFD3djyu9RpBJPHGPRb1N9zM9N7TgvG/F5zyvcqg606WWPZg9NTx2h429dGXDvQGE1DsBFqA8EZEaPL6jEztHFYE8to6O"
        "vIiDBDyfLTc99x8TvFMCOzzCum284FMMPCAUCz33/5C8mkWrvOT7g7zYup+8WLF9PHMEDDxAY/w7dEFdPHQpMT17tVE65/uKvUAb"
        "vLxTxpI8Pkf7vP70Kr2R+g08gz7PvDwSdTwhZeu8WoKEvVb56jxJzrE7FA3QPQCUDT1ar9U7AiSePDXWXL01DZS8f48zPA/l1z00"
        "q8I9AaB8vIWk6LwobAw9aYNEunYUWT2h9Yk62ObTPPDyK72hR5+8I26hu31FdT2wYB08mxefvPHcVz2NNZM8aPKovAcwET0r8pY9"
        "2hu4vbPZ0TsLIx2932crPUjKYru5RFa9hO1wPHLyrz2tmu88CH/kPACOiD0OdS48tkhEO9z1QL3yHiC9/9sQPP4SXb0KkIa99eT4"
        "PJ03g7zx35e9l+VFvHQZQT2E6fm8Jp0BPq1Jgj0jEyw9n7e0PPV2qj2w+M69JFoYvGkGjTxVVIw8OoCGvTzZJb2wYUS8IBXYvJIZ"
        "Dz1oD8e8EDrKva4kZLxpDA295XVdPesTJz2/b5Q8nphqPChLKrwJtfq8LozVPIISI74pZ3a9KdWrPD4zpIm4euk8GpCMvbOqlDxU"
        "m8Y737DSOylguLxuswg9s9m8PMGquL1EMR0981RQPbtT+rziWeq9a56PPFBYIzy+WmQ8vjIjvdF0Ez2SvKm8571lvQgurD0B+jQ9"
        "GvaducOegzw7Ij88cEyfPZiyrzyPPv+7XRCBvaX3jz2sPIW9BxYpPGeKMrxnYkS9bvMsvQQhhTqOfsi8mDwkPIRgGTyBj5S9Uk4C"
        "O7a6fjwfFRK9xp8XPUtWijwOT3w9j25PPrFRkD18KfU8RvGpPD6JzTz//6I8X8vouozrJD3exq68A3/hvS7RFT00QRE9NcQyPeA/"
        "o7yeELE95y/FPVmI2TwYKgs9q1ZUvRBnHD0ZGug8s/8ruzWN1D2S8P28YQWRvYaao7yLnig9lr5avI49Z73JoCq8mkCGO1Ja+Lzz"
        "nQW+QvDCvZ5tHz3rAs29HyXyO/MPwDxSyFC9t4SXu02Xaj3xn8M84tOCPYg82D3BeOK9Li/pvFTNDD2DccY7F06Xu6HQnwmP5JY8"
        "Ij94vNmGA73kpga9fi1vvQMH4LyZInK6GJc9va45C7zy1689S8LoPAU2Yjy4ebw9+4ouvDyNJD6+ccA8566XPaGC2z2jaZ29dpIt"
        "PYIiJL0xwW+7lMhjvAGmT7xqosq6e13rvBSZ5j0fjti9YecnvdLkNb2Ujak8C1bUvXtvLb3YjW09pJ+xPPKoPL13xj29gWEvvROF"
        "nbzgrJq8/sPHvIcSaj0TbUy9zRbMPT/5Fb0En4O8FpTvvEyO5TvOzUY9XTM5PFfg7bwPDUq9qa2CPTlYMr5IDzY9thSEPUd3az1U"
        "Ezm9LBrPPbbTEDy4Udk6htYEPa4Jkb165K88uo+EPaJrer0cHBK7no2DPL5uqzuja1g5Kk2PPGf+wz1W+OU89OFtvSqwBj2EeuI8"
        "Xx/BvD2cG723wTi9A/m5vbYiozwKhLe9+jNwPX7a4r0PVlK9idElvJ1FxzyXjgc94X+KvVEAA7ykvdi8dr5/Ot5qtD3MOa+8uu/r"
        "vI5hZrKS62E832hxvQ08Cj4hsQ+8PtY5PNU3X7xsDI87eHQEPgLONrzr9+08Q6ybPU0hijx22I+8rSF3PWejVT3U/e66PrEkvRgW"
        "gDwMhuK8LwYvvaqndT0boMm7jESjPUbzDbuZIpS8ivQ3PXxSSr0tI3o9VmBFPRtN6Dz1ClE9U2YjvfLyHj1w7l48gi20vEN3TD0U"
        "K4S8POHpPUlnlzvAzjq9CjUwu0gx/b0WgcK7Hp9OPLtpAb6jXHw8+26cPRQvnTyv+rO97xyDPcpmr72zBp87sLaQPAbcVzwaHS+5"
        "YDskvSHROz2DeUS9Vns7vfuwxzojcSk8ecU6PV8KqbzKO4e6"
    ),
}


# ----------------------------------------------------------------------------------------------------
# simulator fixes (envs/sim_fixes.py)


def test_joint_helper_shim_is_used_exactly_where_the_stock_helpers_fail():
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    model = mujoco.MjModel.from_xml_string(JOINTS_XML)
    try:
        mujoco_utils.get_joint_qpos(model, mujoco.MjData(model), "robot0:slide")
        stock_works = True
    except AssertionError:
        stock_works = False
    assert sim_fixes.gymnasium_robotics_joint_helpers_broken() is not stock_works
    assert (sim_fixes.fetch_mujoco_utils() is mujoco_utils) is stock_works


def test_patched_joint_helpers_read_and_write_each_joints_own_slice():
    import mujoco

    model = mujoco.MjModel.from_xml_string(JOINTS_XML)
    data = mujoco.MjData(model)
    data.qpos[:] = np.arange(model.nq) + 0.5
    data.qvel[:] = -np.arange(model.nv) - 0.25
    utils = sim_fixes._patched_mujoco_utils()
    free = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "object0:joint")
    qa, va = model.jnt_qposadr[free], model.jnt_dofadr[free]
    np.testing.assert_array_equal(utils.get_joint_qpos(model, data, "object0:joint"), data.qpos[qa : qa + 7])
    np.testing.assert_array_equal(utils.get_joint_qvel(model, data, "object0:joint"), data.qvel[va : va + 6])
    assert utils.get_joint_qpos(model, data, "robot0:hinge").shape == (1,)
    utils.set_joint_qpos(model, data, "robot0:slide", 7.0)
    assert data.qpos[model.jnt_qposadr[0]] == 7.0
    pos, vel = utils.robot_get_obs(model, data, ["robot0:slide", "robot0:hinge", "object0:joint"])
    assert pos.shape == vel.shape == (2,) and pos[0] == 7.0
    with pytest.raises(KeyError, match="nope"):
        utils.get_joint_qpos(model, data, "nope")
    if not sim_fixes.gymnasium_robotics_joint_helpers_broken():  # stock works here: same values
        from gymnasium_robotics.utils import mujoco_utils

        for name in ("robot0:slide", "robot0:hinge", "object0:joint"):
            np.testing.assert_array_equal(
                mujoco_utils.get_joint_qpos(model, data, name), utils.get_joint_qpos(model, data, name)
            )


def test_metaworld_weld_fix_is_gated_on_the_eq_data_size_and_keeps_metaworlds_weld():
    import mujoco

    from lerobot_anchors.envs.metaworld_sim import _make_metaworld_env

    needed = sim_fixes.metaworld_weld_fix_needed()
    assert needed is (int(mujoco.mjNEQDATA) != 11)
    patched = sim_fixes.patch_metaworld_mocap_welds()
    assert patched is needed and sim_fixes.patch_metaworld_mocap_welds() is patched  # idempotent
    env = _make_metaworld_env("drawer-open-v3")  # raises "could not broadcast" where the fix is missing
    try:
        env.reset()
        welds = [i for i in range(env.model.neq) if env.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD]
        assert welds
        for i in welds:
            row = env.model.eq_data[i]
            np.testing.assert_array_equal(row[:11], sim_fixes._METAWORLD_WELD)
            assert not row[11:].any()
    finally:
        env.close()


def test_metaworld_config_is_found_where_this_lerobot_keeps_it():
    path = compat.lerobot_metaworld_config_path()
    assert path.parent.name == ("integrations" if SIM_SETTINGS else "envs")
    descriptions = json.loads(path.read_text())["TASK_DESCRIPTIONS"]
    assert "button-press-v3" in descriptions and len(descriptions) >= 50
    assert (
        MetaWorldPairsSuite(tasks="button-press-v3").task_description("button-press-v3") == "press a button"
    )


# ----------------------------------------------------------------------------------------------------
# LeRobot's env route


@pytest.mark.parametrize(
    "cfg_cls, task", [(FetchGoalsEnv, "push_left,lift_center"), (MetaWorldPairsEnv, PAIR)]
)
def test_env_types_take_the_route_of_the_installed_lerobot(cfg_cls, task):
    from lerobot.envs.configs import EnvConfig

    cfg = cfg_cls(task=task)
    assert (type(cfg).create_envs is not EnvConfig.create_envs) is not SIM_SETTINGS
    settings = cfg.sim_settings()
    assert settings["type"] == "envhub" and settings["task"] == task
    kwargs = settings["kwargs"]
    assert kwargs["hub_path"] == str(ENVHUB_DIR) and (ENVHUB_DIR / "env.py").is_file()
    assert kwargs["trust_remote_code"] is True
    assert json.loads(json.dumps(kwargs["make_env_kwargs"]))["suite"] == cfg.type  # JSON-safe settings


def _load_env_py():
    """``envs/envhub/env.py`` loaded by path, as LeRobot 0.7's envhub integration loads it."""
    spec = importlib.util.spec_from_file_location("hub_env_anchors_test", ENVHUB_DIR / "env.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_envhub_env_py_gives_one_suite_per_task_without_simulating():
    module = _load_env_py()
    cfg = FetchGoalsEnv(task="push_left,lift_center")
    kwargs = cfg.sim_settings()["kwargs"]["make_env_kwargs"]
    envs = module.make_env(n_envs=2, use_async_envs=False, **kwargs)
    try:
        assert list(envs) == ["push_left", "lift_center"] and all(list(g) == [0] for g in envs.values())
        vec = envs["lift_center"][0]
        assert len(vec.env_fns) == 2 and all(e.unwrapped._sim is None for e in vec.envs)  # no MuJoCo model
        assert vec.envs[0].task_description == "lift the block above the centre of the table"
    finally:
        for g in envs.values():
            g[0].close()
    declared = module.sim_settings("push_left", **kwargs)
    feats = cfg.make_suite().features()
    # The state-only suite also reports its rendered view (LeRobot 0.7 records eval videos from it).
    assert declared["features"] == {
        **{k: list(v["shape"]) for k, v in feats.items()},
        "observation.images.eval_view": [84, 84, 3],
    }
    obs, _ = envs_view_reset(module, kwargs)
    assert obs["pixels"]["eval_view"].shape == (84, 84, 3) and obs["pixels"]["eval_view"].dtype == np.uint8
    assert set(obs) == {"agent_pos", "environment_state", "pixels"}
    assert declared["fps"] == 25 and declared["control_mode"] == "delta"
    assert declared["action_names"] == ["dx", "dy", "dz", "gripper"]


@pytest.mark.parametrize(
    "suite_name, task", [("fetch_goals", "place_left_high"), ("metaworld_pairs", PAIR[:14])]
)
def test_the_eval_view_does_not_change_the_physics(suite_name, task):
    """LeRobot 0.7's eval frame is rendered every step; the episode must still match an unrendered one
    bit for bit (gymnasium-robotics' render runs mj_forward, which would shift Fetch by ~5e-4)."""
    from lerobot_anchors.envs.lerobot_env import _make_single_with_view

    suite = make_suite(suite_name, tasks=[task])
    plain, viewed = suite.make_env(task), _make_single_with_view(suite, task)
    a, _ = plain.reset(seed=7)
    b, _ = viewed.reset(seed=7)
    ea, eb = suite.make_expert(plain), suite.make_expert(viewed)
    for _ in range(12):
        for key in ("agent_pos", "environment_state"):
            np.testing.assert_array_equal(a[key], b[key])
        a, *_ = plain.step(ea(plain, a))
        b, *_ = viewed.step(eb(viewed, b))
    assert b["pixels"]["eval_view"].shape == suite.frame_shape and b["pixels"]["eval_view"].std() > 5
    plain.close()
    viewed.close()


def envs_view_reset(module, kwargs: dict):
    """Reset one single env of the envhub route (the state-only suite plus its eval view)."""
    envs = module.make_env(n_envs=1, use_async_envs=False, **kwargs)
    try:
        env = envs["lift_center"][0].env_fns[0]()
        out = env.reset(seed=0)
        assert env.observation_space["pixels"]["eval_view"].shape == (84, 84, 3)
        env.close()
        return out
    finally:
        for g in envs.values():
            g[0].close()


@pytest.mark.integration
def test_rollout_discovers_and_evaluates_tasks_through_make_env(fetch_dataset):
    """``eval/rollout.py`` on the installed LeRobot: task discovery (reset, then read the text) and a real
    evaluation of a (random) diffusion policy through ``eval_policy_all`` (~20-40 s)."""
    import torch
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_anchors.eval.rollout import discover_env_tasks, evaluate_tasks, match_tasks_to_env

    torch.manual_seed(0)
    repo_id, root = fetch_dataset
    meta = LeRobotDataset(repo_id, root=root, video_backend="pyav").meta
    env_cfg = FetchGoalsEnv(task="push_left,push_right,push_far", episode_length=4)
    found = discover_env_tasks(env_cfg)
    tasks = ["push the block to the right", "push the block to the left"]
    task_map = match_tasks_to_env(tasks, found, env_cfg.type)
    assert set(found) == {*tasks, "push the block away from the robot"}
    # 0.7: one suite per task (envs[task][0]); 0.6.1: one suite, tasks by position.
    assert {t.group for t in task_map.values()} == (
        {"push_right", "push_left"} if SIM_SETTINGS else {"fetch_goals"}
    )
    with pytest.raises(ValueError, match="no task whose description matches"):
        match_tasks_to_env(["fly"], found, env_cfg.type)
    policy_cfg = DiffusionConfig(
        n_obs_steps=2, horizon=8, n_action_steps=4, drop_n_last_frames=3, down_dims=(16, 32),
        diffusion_step_embed_dim=16, num_inference_steps=2, noise_scheduler_type="DDIM", device="cpu",
    )  # fmt: skip
    policy = make_policy(policy_cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(policy_cfg, dataset_stats=meta.stats)
    results = evaluate_tasks(
        policy, env_cfg, policy_cfg, tasks, task_map,
        preprocessor=pre, postprocessor=post, n_episodes=2, batch_size=2, seed=0,
    )  # fmt: skip
    assert sorted(results) == sorted(tasks)
    assert all(len(r["successes"]) == 2 and 0.0 <= r["success"] <= 1.0 for r in results.values())


# ----------------------------------------------------------------------------------------------------
# optional extras


def _block(monkeypatch, *modules: str) -> None:
    """Make ``modules`` unimportable (and unfindable) for this test, as if they were not installed."""
    for name in modules:
        monkeypatch.setitem(sys.modules, name, None)


def test_a_suite_without_its_extra_names_the_install_command(monkeypatch):
    _block(monkeypatch, "gymnasium_robotics")
    fetch = re.escape(install_command("fetch"))
    assert install_command("fetch") == "pip install 'lerobot_policy_anchors[fetch]'"
    with pytest.raises(MissingExtraError, match=rf"--env.type=fetch_goals.*gymnasium_robotics.*{fetch}"):
        FetchGoalsEnv()
    with pytest.raises(MissingExtraError, match=rf"--suite=fetch_goals.*{fetch}"):
        make_suite("fetch_goals")
    _block(monkeypatch, "metaworld")
    with pytest.raises(MissingExtraError, match=re.escape("pip install 'lerobot_policy_anchors[metaworld]'")):
        MetaWorldPairsEnv()
    with pytest.raises(MissingExtraError, match=r"--suite=metaworld_pairs"):
        MetaWorldPairsSuite()


def test_language_conditioning_without_its_extra_names_the_install_command(monkeypatch):
    _block(monkeypatch, "sentence_transformers")
    assert not conditioning.language_available()
    language = re.escape("pip install 'lerobot_policy_anchors[language]'")
    for cfg_cls in (FetchGoalsEnv, MetaWorldPairsEnv):
        with pytest.raises(MissingExtraError, match=rf"--env.conditioning=language.*{language}"):
            cfg_cls(conditioning="language")
    with pytest.raises(MissingExtraError, match=language):
        FetchGoalsSuite(conditioning="language")
    FetchGoalsEnv(conditioning="onehot")  # the default needs nothing more


@pytest.mark.e2e
def test_registering_the_env_types_imports_no_simulator():
    """The plugin registers both env types with every simulator missing; only using one asks for it."""
    code = (
        "import sys\n"
        "for m in ('mujoco', 'gymnasium_robotics', 'metaworld', 'sentence_transformers'): sys.modules[m] = None\n"
        "from lerobot_anchors import plugin\n"
        "plugin.register_envs()\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "assert {'fetch_goals', 'metaworld_pairs'} <= set(EnvConfig.get_known_choices())\n"
        "from lerobot_anchors.envs.fetch_goals import FetchGoalsEnv\n"
        "try:\n    FetchGoalsEnv()\nexcept ImportError as e:\n    print('REFUSED', e)\n"
    )
    out = run_python(code)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "REFUSED" in out.stdout and "[fetch]" in out.stdout


@pytest.mark.integration
def test_lerobot_train_without_the_extra_stops_before_any_work(tmp_path, monkeypatch):
    """The exit-code contract through LeRobot's own parser: non-zero, the install command, no output.
    In-process, with MuJoCo made unimportable for the call (as ``_block`` does for the tests above)."""
    _block(monkeypatch, "mujoco")
    with draccus_help_cached():
        out = run_main(
            "lerobot-train",
            "--env.type=fetch_goals",
            "--dataset.repo_id=local/none",
            "--policy.type=diffusion",
            "--policy.push_to_hub=false",
            f"--output_dir={tmp_path / 'out'}",
        )
    assert out.returncode != 0
    assert "pip install 'lerobot_policy_anchors[fetch]'" in out.stderr, out.stderr[-3000:]
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------------------------------
# language embedding


@pytest.mark.skipif(not conditioning.language_available(), reason="the [language] extra is not installed")
def test_language_embedding_equals_the_previous_encoder():
    """sentence-transformers on the packaged MiniLM reproduces the old hand-written encoder to 1e-6."""
    for text, b64 in REFERENCE_B64.items():
        want = np.frombuffer(base64.b64decode("".join(b64)), dtype="<f4")
        got = conditioning.language_embedding(text)
        assert got.dtype == np.float32 and got.shape == (conditioning.LANGUAGE_DIM,)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
        assert abs(float(np.linalg.norm(got)) - 1.0) < 1e-5
    env = FetchGoalsSuite(tasks=["push_left", "push_right"], conditioning="language").make_env("push_left")
    want = conditioning.language_embedding("push the block to the left")
    np.testing.assert_array_equal(env.reset(seed=0)[0]["environment_state"][15:], want)
    env.close()
