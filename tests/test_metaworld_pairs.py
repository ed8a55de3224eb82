"""``metaworld_pairs``: MetaWorld v3 opposite pairs from shared intermediate states, with LeRobot plumbing.

Real MetaWorld/MuJoCo physics and real LeRobot objects throughout; small episode counts keep it fast.
Tiers: unit by default; the expert sweeps, the training and the LeRobot rollouts are integration (their
datasets shared per session through ``session_cache``); the import-lightness check needs a fresh
interpreter (e2e).
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest
from support import generated_by_cli, generated_dataset, run_python

from lerobot_anchors import compat
from lerobot_anchors.envs import metaworld_pairs as mp
from lerobot_anchors.envs import metaworld_scenes as scenes
from lerobot_anchors.envs.common import SuiteConfigError, make_suite
from lerobot_anchors.envs.conditioning import language_available
from lerobot_anchors.envs.metaworld_expert import MetaWorldExpert
from lerobot_anchors.envs.metaworld_sim import MetaWorldPairsGymEnv

PAIR = "drawer-open-v3,drawer-close-v3"
# LeRobot 0.7 builds the plugin's envs from sim_settings: {task: {0: LocalVectorEnv}}, canonical observation
# keys, no autoreset. 0.6.1 calls create_envs: {"metaworld_pairs": {i: SyncVectorEnv}}, SAME_STEP autoreset.
SIM_SETTINGS = compat.make_env_uses_sim_settings()


def envs_by_task(envs: dict, tasks: list[str]) -> dict[str, gym.vector.VectorEnv]:
    """``lerobot.envs.make_env``'s result keyed by task name, on either LeRobot version."""
    if SIM_SETTINGS:
        assert list(envs) == tasks and all(list(g) == [0] for g in envs.values())
        return {t: envs[t][0] for t in tasks}
    assert list(envs) == ["metaworld_pairs"] and sorted(envs["metaworld_pairs"]) == list(range(len(tasks)))
    return {t: envs["metaworld_pairs"][i] for i, t in enumerate(tasks)}


def env_state_key() -> str:
    return "observation.environment_state" if SIM_SETTINGS else "environment_state"


def task_of_entry(entry: dict, tasks: list[str]) -> str:
    """The task of one ``eval_policy_all`` ``per_task`` entry (group = task on 0.7, position on 0.6.1)."""
    return entry["task_group"] if SIM_SETTINGS else tasks[entry["task_id"]]


def close_all(envs: dict) -> None:
    for group in envs.values():
        for vec in group.values():
            vec.close()


@pytest.fixture(scope="module")
def suite() -> mp.MetaWorldPairsSuite:
    return mp.MetaWorldPairsSuite()


def run_episode(suite, env, seed: int, policy: str = "expert", max_steps: int | None = None):
    """(success, steps) for one episode of the expert (or of a do-nothing policy)."""
    obs, info = env.reset(seed=seed)
    assert info["is_success"] is False
    expert = suite.make_expert(env)
    steps = 0
    while steps < (max_steps or suite.episode_length):
        action = expert(env, obs) if policy == "expert" else np.zeros(4, np.float32)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if terminated or truncated:
            break
    return bool(info["is_success"]), steps


@pytest.mark.integration
def test_every_default_task_expert_succeeds_from_mid_states(suite):
    assert suite.task_names() == list(scenes.DEFAULT_TASKS)
    for task in suite.task_names():
        env = suite.make_env(task)
        results = [run_episode(suite, env, seed) for seed in range(20)]
        rate = np.mean([ok for ok, _ in results])
        assert rate >= 0.95, f"{task}: expert success {rate:.2f} over 20 seeded episodes"
        # Doing nothing must not succeed: the start state is strictly between both success regions.
        assert not any(run_episode(suite, env, seed, policy="noop", max_steps=20)[0] for seed in range(3)), (
            task
        )
        env.close()


def test_start_range_lies_between_the_success_regions():
    for scene in scenes.SCENES.values():
        lo, hi = scene.joint_range
        (a_lo, a_hi), (b_lo, b_hi) = (scene.success_at_rest[t] for t in scene.tasks)
        regions = sorted([(a_lo, a_hi), (b_lo, b_hi)])
        assert regions[0][1] < lo < hi < regions[1][0], scene.name


def test_pair_observations_match_at_reset_and_only_conditioning_differs(suite):
    n_cond = len(suite.task_names())
    for pair in scenes.DEFAULT_PAIRS:
        envs = [suite.make_env(t) for t in pair]
        starts = []
        for seed in (0, 1, 7):
            (oa, _), (ob, _) = (e.reset(seed=seed) for e in envs)
            for o in (oa, ob):
                assert o["agent_pos"].dtype == np.float32 and o["environment_state"].dtype == np.float32
            np.testing.assert_array_equal(oa["agent_pos"], ob["agent_pos"])
            np.testing.assert_array_equal(
                oa["environment_state"][:-n_cond], ob["environment_state"][:-n_cond]
            )
            ca, cb = oa["environment_state"][-n_cond:], ob["environment_state"][-n_cond:]
            assert not np.array_equal(ca, cb)
            assert ca[suite.task_names().index(pair[0])] == 1 and cb[suite.task_names().index(pair[1])] == 1
            starts.append(oa["environment_state"][:-n_cond])
        # Seeds matter (MetaWorld would otherwise freeze the start) and the same seed repeats exactly.
        assert not np.allclose(starts[0], starts[1])
        again, _ = envs[0].reset(seed=0)
        np.testing.assert_array_equal(again["environment_state"][:-n_cond], starts[0])
        # The joint sits in the scene's intermediate range, not at a stock (task-revealing) start.
        lo, hi = scenes.TASK_TO_SCENE[pair[0]].joint_range
        assert all(lo <= s[3] <= hi for s in starts)
        for e in envs:
            e.close()


def test_env_and_dataset_features_agree(suite):
    from lerobot.envs.utils import env_to_policy_features
    from lerobot.utils.feature_utils import dataset_to_policy_features

    cfg = mp.MetaWorldPairsEnv()
    ds_features = suite.features()
    from_env = env_to_policy_features(cfg)
    from_ds = dataset_to_policy_features(ds_features)
    assert {k: (v.type, v.shape) for k, v in from_env.items()} == {
        k: (v.type, v.shape) for k, v in from_ds.items()
    }
    assert set(from_env) == {"observation.state", "observation.environment_state", "action"}
    env_dim = ds_features["observation.environment_state"]["shape"][0]
    assert env_dim == 3 + 1 + 1 + len(scenes.DEFAULT_TASKS)
    assert len(ds_features["observation.environment_state"]["names"]) == env_dim
    obs, _ = suite.make_env("window-close-v3").reset(seed=3)
    assert obs["agent_pos"].shape == ds_features["observation.state"]["shape"]
    assert obs["environment_state"].shape == (env_dim,)
    # The generator's registry builds the same suite.
    assert make_suite("metaworld_pairs", tasks=PAIR.split(",")).features()["observation.environment_state"][
        "shape"
    ] == (3 + 1 + 1 + 2,)


def test_vector_envs_expose_task_text_success_and_horizon_through_wrappers():
    from lerobot.envs.factory import make_env

    tasks = PAIR.split(",")
    cfg = mp.MetaWorldPairsEnv(task=PAIR, episode_length=5)
    envs = make_env(cfg, n_envs=2)
    for task, vec in envs_by_task(envs, tasks).items():
        assert vec.num_envs == 2
        obs, _ = vec.reset(seed=[0, 1])  # LeRobot 0.7 reports the task text only after a reset
        assert list(vec.call("task_description")) == [scenes.task_description(task)] * 2
        assert vec.call("_max_episode_steps")[0] == 5
        assert obs[env_state_key()].shape == (2, 7)
        for _ in range(5):
            obs, _, term, trunc, info = vec.step(np.zeros((2, 4), np.float32))
        assert trunc.all() and not term.any()
        # 0.6.1 (SAME_STEP autoreset): the truncating step reports is_success in final_info, where rollout
        # reads it; 0.7 (no autoreset): in info itself.
        final = info["is_success"] if SIM_SETTINGS else info["final_info"]["is_success"]
        assert list(final) == [False, False]
    close_all(envs)
    # Stacked gymnasium 1.x wrappers (as LeRobot's async paths add) still reach the attribute.
    wrapped = gym.wrappers.TimeLimit(gym.wrappers.OrderEnforcing(MetaWorldPairsGymEnv("drawer-open-v3")), 10)
    vec = gym.vector.SyncVectorEnv([lambda: wrapped])
    assert vec.call("task_description") == ("open the drawer",)
    vec.close()


def test_bad_input_names_the_argument_and_the_fix():
    with pytest.raises(SuiteConfigError, match=r"--env.task.*drawer-opne-v3.*allowed"):
        mp.MetaWorldPairsEnv(task="drawer-opne-v3,drawer-close-v3")
    with pytest.raises(SuiteConfigError, match=r"--env.conditioning.*allowed: onehot, language"):
        mp.MetaWorldPairsEnv(conditioning="bits")
    with pytest.raises(SuiteConfigError, match="more than once"):
        mp.MetaWorldPairsSuite(tasks="drawer-open-v3,drawer-open-v3")
    env = MetaWorldPairsGymEnv("drawer-open-v3")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(4))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="`action` must have 4 values"):
        env.step(np.zeros(3))


def test_any_metaworld_task_can_be_listed():
    """A task outside the built-in scenes keeps MetaWorld's own start distribution, seeded by reset."""
    suite = mp.MetaWorldPairsSuite(tasks="button-press-v3,drawer-open-v3")
    env = suite.make_env("button-press-v3")
    a, _ = env.reset(seed=0)
    b, _ = env.reset(seed=1)
    assert a["environment_state"].shape == (3 + 1 + 1 + 2,)
    assert not np.allclose(a["environment_state"][:3], b["environment_state"][:3])
    ok, _ = run_episode(suite, env, seed=0)
    assert ok
    assert suite.task_description("button-press-v3") == "press a button"


@pytest.mark.skipif(not language_available(), reason="the [language] extra is not installed")
def test_language_conditioning_appends_the_instruction_embedding():
    cfg = mp.MetaWorldPairsEnv(task=PAIR, conditioning="language")
    assert cfg.features["environment_state"].shape == (5 + 384,)
    suite = mp.MetaWorldPairsSuite(PAIR, conditioning="language")
    (oa, _), (ob, _) = (suite.make_env(t).reset(seed=2) for t in PAIR.split(","))
    np.testing.assert_array_equal(oa["environment_state"][:5], ob["environment_state"][:5])
    ca, cb = oa["environment_state"][5:], ob["environment_state"][5:]
    assert abs(np.linalg.norm(ca) - 1) < 1e-4 and 0.3 < float(ca @ cb) < 0.999


@pytest.mark.integration
def test_generated_pair_dataset_trains_diffusion_and_evaluates_through_lerobot(session_cache):
    import torch
    from lerobot.configs.types import PipelineFeatureType
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.processor import PolicyProcessorPipeline, ProcessorStep, TransitionKey
    from lerobot.scripts.lerobot_eval import eval_policy_all

    torch.set_num_threads(1)
    torch.manual_seed(0)
    tasks = PAIR.split(",")
    root, report = generated_dataset(
        session_cache, "metaworld_pairs", tasks, episodes_per_task=3, repo_id="local/mw_pair", seed=0
    )
    assert report.complete and [t.successes for t in report.tasks] == [3, 3]

    cfg = DiffusionConfig(
        n_obs_steps=2, horizon=8, n_action_steps=4, drop_n_last_frames=3, down_dims=(16, 32),
        diffusion_step_embed_dim=16, num_inference_steps=3, noise_scheduler_type="DDIM", device="cpu",
    )  # fmt: skip
    meta = LeRobotDataset("local/mw_pair", root=root, video_backend="pyav").meta
    ds = LeRobotDataset(
        "local/mw_pair",
        root=root,
        video_backend="pyav",
        delta_timestamps=resolve_delta_timestamps(cfg, meta),
    )
    assert ds.num_episodes == 6 and set(ds.meta.tasks.index) == {"open the drawer", "close the drawer"}
    item = ds[0]
    assert item["observation.environment_state"].shape == (2, 7) and item["action"].shape == (8, 4)

    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True)))
    loss, _ = policy.forward(pre(batch))
    loss.backward()
    torch.optim.Adam(policy.parameters(), lr=1e-3).step()
    assert torch.isfinite(loss)

    class RecordTask(ProcessorStep):
        """Records the task strings LeRobot's rollout attaches to each observation batch."""

        def __init__(self) -> None:
            self.seen: list[str] = []

        def __call__(self, transition):
            self.seen.extend(transition[TransitionKey.COMPLEMENTARY_DATA]["task"])
            return transition

        def transform_features(self, features: dict[PipelineFeatureType, dict]) -> dict:
            return features

    env_cfg = mp.MetaWorldPairsEnv(task=PAIR, episode_length=12)
    envs = make_env(env_cfg, n_envs=2)
    envs_by_task(envs, tasks)  # the shape of make_env's result on this LeRobot
    _, env_post = make_env_pre_post_processors(env_cfg, cfg)
    recorder = RecordTask()
    out = eval_policy_all(
        envs,
        policy,
        PolicyProcessorPipeline(steps=[recorder]),
        env_post,
        pre,
        post,
        n_episodes=2,
        start_seed=0,
    )
    per_task = {task_of_entry(t, tasks): t["metrics"]["successes"] for t in out["per_task"]}
    assert sorted(per_task) == sorted(tasks) and all(len(s) == 2 for s in per_task.values())
    assert out["overall"]["n_episodes"] == 4
    assert set(recorder.seen) == {"open the drawer", "close the drawer"}


def test_pixel_observations_are_task_agnostic_and_features_match():
    """Optional RGB view: same picture for both tasks of a pair (MetaWorld's goal site is hidden)."""
    from lerobot.envs.utils import env_to_policy_features
    from lerobot.utils.feature_utils import dataset_to_policy_features

    suite = mp.MetaWorldPairsSuite(PAIR, obs_type="pixels_agent_pos", render_size=32)
    try:
        (oa, _), (ob, _) = (suite.make_env(t).reset(seed=4) for t in PAIR.split(","))
    except Exception as e:  # no GL backend on this machine
        pytest.skip(f"MuJoCo cannot render here ({type(e).__name__}: {e}); set MUJOCO_GL=egl")
    assert oa["pixels"].shape == (32, 32, 3) and oa["pixels"].dtype == np.uint8 and oa["pixels"].std() > 5
    np.testing.assert_array_equal(oa["pixels"], ob["pixels"])
    cfg = mp.MetaWorldPairsEnv(task=PAIR, obs_type="pixels_agent_pos", render_size=32)
    from_env = {k: (v.type, v.shape) for k, v in env_to_policy_features(cfg).items()}
    from_ds = {k: (v.type, v.shape) for k, v in dataset_to_policy_features(suite.features()).items()}
    assert from_env == from_ds and from_env["observation.image"][1] == (3, 32, 32)


def test_headless_machine_gets_an_offscreen_gl_backend(monkeypatch, caplog):
    """No display and no MUJOCO_GL: egl when libEGL exists, else osmesa (with a warning); a user's choice,
    a display, or an already imported MuJoCo are left alone."""
    import ctypes.util
    import sys

    from lerobot_anchors.envs.metaworld_sim import choose_headless_gl

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delitem(sys.modules, "mujoco", raising=False)
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert choose_headless_gl() is None and os.environ["MUJOCO_GL"] == "osmesa"  # the user's choice
    monkeypatch.delenv("MUJOCO_GL")
    libraries = {"EGL": "libEGL.so.1", "OSMesa": "libOSMesa.so.8"}
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: libraries.get(name))
    assert choose_headless_gl() == "egl" and os.environ["MUJOCO_GL"] == "egl"
    monkeypatch.delenv("MUJOCO_GL")
    del libraries["EGL"]
    with caplog.at_level("WARNING"):
        assert choose_headless_gl() == "osmesa" and os.environ["MUJOCO_GL"] == "osmesa"
    assert "MUJOCO_GL=osmesa" in caplog.text
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setenv("DISPLAY", ":0")
    assert choose_headless_gl() is None and "MUJOCO_GL" not in os.environ  # GLFW has a display


@pytest.mark.integration
def test_camera_mode_writes_lerobot_video_that_a_continual_replay_trains_on(session_cache):
    """``lerobot-anchors-generate --video=true`` in camera mode: the MuJoCo frames go through LeRobot's writer
    and encoder as MP4 (like ``lerobot-record``), read back with ``LeRobotDataset``, and a continual replay
    (the CLI's data path: the video decoded once into the cache) trains a camera diffusion policy on it."""
    import json

    import torch
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies import make_policy
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_anchors.api import ContinualReplay
    from lerobot_anchors.data.generate import load_report

    torch.set_num_threads(1)
    repo = "local/mw_video"
    options = {"obs_type": "pixels_agent_pos", "render_size": 32}
    root, res = generated_by_cli(
        session_cache,
        "--suite=metaworld_pairs", f"--tasks=[{PAIR}]", "--episodes_per_task=1", f"--repo_id={repo}",
        f"--suite_options={json.dumps(options)}", "--video=true", "--progress=false",
    )  # fmt: skip
    code, err = res.returncode, res.stderr
    if code != 0 and "MuJoCo could not render" in err:
        pytest.skip(f"no OpenGL backend on this machine: {err[-300:]}")
    assert code == 0, err[-3000:]
    report = load_report(root)
    assert report["video"] is True and [t["successes"] for t in report["tasks"]] == [1, 1]

    ds = LeRobotDataset(repo, root=root, video_backend="pyav")
    cam = "observation.image"
    assert ds.meta.video_keys == [cam] and ds.meta.features[cam]["shape"] == (32, 32, 3)
    assert (root / "videos" / cam).is_dir() and cam not in ds.hf_dataset.column_names  # MP4, not parquet
    assert set(ds.meta.tasks.index) == {"open the drawer", "close the drawer"} and ds.num_episodes == 2
    # frame 0 is the env's first observation for the episode's seed (up to the lossy codec)
    suite = mp.MetaWorldPairsSuite(PAIR, **options)
    obs, _ = suite.make_env(PAIR.split(",")[0]).reset(seed=report["tasks"][0]["seeds"][0])
    decoded = (ds[0][cam] * 255).permute(1, 2, 0).numpy()
    assert decoded.shape == obs["pixels"].shape and np.abs(decoded - obs["pixels"]).mean() < 12

    cfg = DiffusionConfig(
        device="cpu", n_obs_steps=2, horizon=8, n_action_steps=4, drop_n_last_frames=3, down_dims=(16, 32),
        diffusion_step_embed_dim=16, num_inference_steps=3, noise_scheduler_type="DDIM", crop_shape=None,
        pretrained_backbone_weights=None, use_group_norm=True, spatial_softmax_num_keypoints=8,
    )  # fmt: skip
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    with ContinualReplay(
        policy, [f"{repo}@{root}"], sampler="random", budget=0.5, heldout_episodes=0, use_imagenet_stats=False
    ) as replay:
        assert replay.data.nbytes >= ds.meta.total_frames * 3 * 32 * 32  # the decoded video cache, in memory
        replay.build_buffer(0)
        manifest = replay.build_buffer(1)
        optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
        for batch in replay.dataloader(1, batch_size=4, num_batches=2):
            assert batch[cam].shape == (4, 2, 3, 32, 32)
            assert set(batch["index"][2:].tolist()) <= set(manifest.indices.tolist())  # replayed open-drawer frames
            loss, _ = policy.forward(replay.preprocess(batch))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            assert torch.isfinite(loss)


def make_expert_policy(by_task: dict[str, gym.vector.VectorEnv]):
    """The shipped experts as a LeRobot ``PreTrainedPolicy`` for ``eval_policy_all`` (a scripted oracle).

    The task is read from the one-hot conditioning of the observation batch, as a learned policy must;
    the expert itself reads the privileged MetaWorld state of that task's single envs (a ``SyncVectorEnv``'s
    ``envs`` on 0.6.1, a sync ``LocalVectorEnv``'s ``_envs``, built by its reset, on 0.7).
    """
    import torch
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.pretrained import PreTrainedPolicy

    class ExpertPolicy(PreTrainedPolicy):
        config_class = DiffusionConfig
        name = "metaworld_pairs_expert"

        def get_optim_params(self) -> list:
            return []

        def reset(self) -> None:
            pass

        def forward(self, batch: dict):  # pragma: no cover - never trained
            raise NotImplementedError

        def predict_action_chunk(self, batch: dict) -> torch.Tensor:
            return self.select_action(batch)[:, None]

        def select_action(self, batch: dict) -> torch.Tensor:
            cond = batch["observation.environment_state"][:, -len(by_task) :]
            (task_id,) = set(cond.argmax(dim=1).tolist())
            vec = list(by_task.values())[task_id]
            subs = vec.envs if hasattr(vec, "envs") else vec._envs
            return torch.from_numpy(np.stack([MetaWorldExpert(e.unwrapped.task)(e, None) for e in subs]))

    return ExpertPolicy(DiffusionConfig(device="cpu"))


@pytest.mark.integration
def test_lerobot_eval_counts_expert_successes_per_task():
    """Success travels env -> VectorEnv info -> LeRobot's rollout -> ``eval_policy_all`` per-task results."""
    from lerobot.envs.factory import make_env
    from lerobot.processor import (
        PolicyProcessorPipeline,
        policy_action_to_transition,
        transition_to_policy_action,
    )
    from lerobot.scripts.lerobot_eval import eval_policy_all

    tasks = ["door-lock-v3", "door-unlock-v3"]
    envs = make_env(mp.MetaWorldPairsEnv(task=",".join(tasks)), n_envs=2)
    identity = PolicyProcessorPipeline(steps=[])
    identity_action = PolicyProcessorPipeline(
        steps=[], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
    )
    policy = make_expert_policy(envs_by_task(envs, tasks))
    out = eval_policy_all(
        envs, policy, identity, identity, identity, identity_action, n_episodes=2, start_seed=0
    )
    per_task = {task_of_entry(t, tasks): t["metrics"]["successes"] for t in out["per_task"]}
    assert per_task == {"door-lock-v3": [True, True], "door-unlock-v3": [True, True]}
    assert out["overall"]["pc_success"] == 100.0


@pytest.mark.e2e
def test_module_import_is_light():
    """Imported by every LeRobot command through the plugin: MetaWorld/MuJoCo load only when envs are built."""
    code = (
        "import sys, lerobot_anchors.envs.metaworld_pairs as m\n"
        "m.MetaWorldPairsEnv(); m.MetaWorldPairsSuite().features()\n"
        "print(sorted(k for k in ('metaworld', 'mujoco') if k in sys.modules))\n"
    )
    out = run_python(code)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"
