"""fetch_goals: experts, hidden goals, LeRobot env type, conditioning (real MuJoCo, real LeRobot).

Tiers: unit (in-process MuJoCo and LeRobot env objects), except the import-lightness check (a fresh
interpreter) and the async vector env (LeRobot starts worker processes): e2e."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from support import run_python

from lerobot_anchors import compat
from lerobot_anchors.envs import conditioning
from lerobot_anchors.envs.common import SUITES, SuiteConfigError, make_suite
from lerobot_anchors.envs.fetch_goals import FetchGoalsEnv, FetchGoalsSuite
from lerobot_anchors.envs.fetch_tasks import BLOCK_STATE_DIM, CONFLICTING_PAIRS, TASK_NAMES

N_EPISODES = 20
# LeRobot 0.7 builds the plugin's envs from sim_settings (one suite per task, canonical observation keys,
# no autoreset); 0.6.1 calls create_envs ({suite: {i: env}}, the env's own keys, SAME_STEP autoreset).
SIM_SETTINGS = compat.make_env_uses_sim_settings()


def task_env(envs: dict, suite: str, tasks: list[str], task: str):
    """The vector env of ``task`` in ``lerobot.envs.make_env``'s result, on either LeRobot version."""
    return envs[task][0] if SIM_SETTINGS else envs[suite][tasks.index(task)]


def obs_key(key: str) -> str:
    """The observation key a LeRobot vector env uses for the env's ``key`` (0.7 canonicalises them)."""
    canonical = {"agent_pos": "observation.state", "environment_state": "observation.environment_state"}
    return canonical[key] if SIM_SETTINGS else key


def final_success(info: dict):
    """``is_success`` of the step that ended the episode (0.6.1: in ``final_info``, SAME_STEP autoreset)."""
    return info["is_success"] if SIM_SETTINGS else info["final_info"]["is_success"]


@pytest.mark.e2e
def test_import_is_light():
    """The plugin imports this module in every LeRobot command: no simulator import at module level."""
    code = (
        "import sys, lerobot_anchors.envs.fetch_goals as m; "
        "bad = [k for k in ('mujoco', 'gymnasium_robotics', 'lerobot_anchors.envs.fetch_sim') if k in sys.modules]; "
        "assert not bad, bad; from lerobot_anchors.envs.common import SUITES; assert SUITES['fetch_goals'] is m.FetchGoalsSuite"
    )
    out = run_python(code)
    assert out.returncode == 0, out.stderr[-2000:]


@pytest.fixture(scope="module")
def suite() -> FetchGoalsSuite:
    return FetchGoalsSuite()


@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_success(suite, task):
    """>= 95 % of 20 seeded episodes reach the hidden goal, and the expert then holds it."""
    env = suite.make_env(task)
    successes, held = 0, 0
    for ep in range(N_EPISODES):
        obs, _ = env.reset(seed=1000 + ep)
        expert = suite.make_expert(env)
        first = None
        for t in range(suite.episode_length):
            obs, _, terminated, truncated, info = env.step(expert(env, obs))
            assert not terminated
            if info["is_success"] and first is None:
                first = t
            if first is not None and t >= first + 5:  # still at the goal 5 steps later: it holds
                held += bool(info["is_success"])
                break
        successes += first is not None
    env.close()
    assert successes >= 0.95 * N_EPISODES, f"{task}: {successes}/{N_EPISODES}"
    assert held >= 0.95 * N_EPISODES, f"{task}: held {held}/{N_EPISODES}"


def test_episode_runs_to_truncation_after_success(suite):
    env = suite.make_env("lift_center")
    obs, _ = env.reset(seed=0)
    expert = suite.make_expert(env)
    flags = []
    for _ in range(suite.episode_length):
        obs, _, terminated, truncated, info = env.step(expert(env, obs))
        flags.append((terminated, truncated, info["is_success"]))
    assert not any(f[0] for f in flags)
    assert [f[1] for f in flags] == [False] * (suite.episode_length - 1) + [True]
    assert flags[-1][2], "the expert should still hold the block at the goal at the last step"


@pytest.mark.parametrize("pair", CONFLICTING_PAIRS)
def test_conflicting_pairs_share_reset_observation(suite, pair):
    """Same seed => identical observation except the conditioning. Running both experts in lockstep, the
    observations stay identical until a step where the actions differ: the same state asks for two
    different actions (at once for opposite pushes, after the shared grasp for opposite places)."""
    a, b = (suite.make_env(t) for t in pair)
    for seed in (0, 7, 123):
        oa, _ = a.reset(seed=seed)
        ob, _ = b.reset(seed=seed)
        assert set(oa) == {"agent_pos", "environment_state"}  # no desired_goal
        assert not np.array_equal(
            oa["environment_state"][BLOCK_STATE_DIM:], ob["environment_state"][BLOCK_STATE_DIM:]
        )
        assert np.linalg.norm(a.goal - b.goal) > 0.1  # success regions (5 cm) do not overlap
        ea, eb = suite.make_expert(a), suite.make_expert(b)
        conflict_step = None
        for t in range(suite.episode_length):
            np.testing.assert_array_equal(oa["agent_pos"], ob["agent_pos"])
            np.testing.assert_array_equal(
                oa["environment_state"][:BLOCK_STATE_DIM], ob["environment_state"][:BLOCK_STATE_DIM]
            )
            act_a, act_b = ea(a, oa), eb(b, ob)
            if np.abs(act_a - act_b).max() > 0.2:
                conflict_step = t
                break
            oa, *_ = a.step(act_a)
            ob, *_ = b.step(act_b)
        assert conflict_step is not None and conflict_step < 15, (pair, seed, conflict_step)


def test_block_start_range_and_seeding(suite):
    env = suite.make_env("push_far")
    starts = []
    for seed in range(30):
        env.reset(seed=seed)
        starts.append(env.block_pos[:2] - env.sim.initial_gripper_xpos[:2])
    starts = np.array(starts)
    assert np.abs(starts).max() <= suite.block_range + 1e-6
    assert starts.std(axis=0).min() > 0.01  # it is random...
    env.reset(seed=5)
    p = env.block_pos
    env.reset(seed=5)
    np.testing.assert_array_equal(p, env.block_pos)  # ...and seeded


def test_env_config_make_env_and_task_text():
    """LeRobot's make_env: one vector env per task, task text reachable as lerobot_eval reads it."""
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import check_env_attributes_and_types, env_to_policy_features

    tasks = ["push_left", "push_right"]
    cfg = FetchGoalsEnv(task=",".join(tasks))
    # create_envs is overridden only where LeRobot calls it (0.7's make_env refuses an override).
    assert (type(cfg).create_envs is not EnvConfig.create_envs) is not SIM_SETTINGS
    envs = make_env(cfg, n_envs=2)
    if SIM_SETTINGS:
        assert list(envs) == tasks and all(sorted(g) == [0] for g in envs.values())
    else:
        assert list(envs) == ["fetch_goals"] and sorted(envs["fetch_goals"]) == [0, 1]
    vec = task_env(envs, "fetch_goals", tasks, "push_right")
    obs, _ = vec.reset(seed=[3, 4])  # LeRobot 0.7 reports the task text only after a reset
    assert list(vec.call("task_description")) == ["push the block to the right"] * 2
    assert list(vec.call("task")) == ["push_right"] * 2
    assert vec.call("_max_episode_steps")[0] == cfg.episode_length
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env_attributes_and_types(vec)  # warns if task/task_description are unreachable
    policy_feats = env_to_policy_features(cfg)
    for key, feature in (
        ("agent_pos", "observation.state"),
        ("environment_state", "observation.environment_state"),
    ):
        assert tuple(obs[obs_key(key)].shape[1:]) == policy_feats[feature].shape
    assert obs[obs_key("environment_state")].shape == (2, BLOCK_STATE_DIM + 2)
    np.testing.assert_array_equal(obs[obs_key("environment_state")][:, BLOCK_STATE_DIM:], [[0, 1], [0, 1]])
    for _ in range(cfg.episode_length):
        obs, _, _, truncated, info = vec.step(np.zeros((2, 4), np.float32))
    assert truncated.all() and len(final_success(info)) == 2
    for group in envs.values():
        for v in group.values():
            v.close()


def test_env_matches_the_suite_env_bit_for_bit():
    """Whatever route LeRobot takes, its vector env steps the same single env as the dataset generator."""
    from lerobot.envs.factory import make_env

    tasks = ["push_left", "place_left_high"]
    cfg = FetchGoalsEnv(task=",".join(tasks))
    envs = make_env(cfg, n_envs=1)
    vec = task_env(envs, "fetch_goals", tasks, "place_left_high")
    single = cfg.make_suite().make_env("place_left_high")
    obs, _ = vec.reset(seed=[7])
    ref, _ = single.reset(seed=7)
    expert = cfg.make_suite().make_expert(single)
    for _ in range(5):
        for key in ("agent_pos", "environment_state"):
            np.testing.assert_array_equal(obs[obs_key(key)][0], ref[key])
        action = expert(single, ref)
        obs, *_ = vec.step(action[None])
        ref, *_ = single.step(action)
    single.close()
    for group in envs.values():
        for v in group.values():
            v.close()


def test_task_text_through_gym_wrappers(suite):
    """gymnasium 1.x wrappers do not forward attributes; LeRobot's env.call uses get_wrapper_attr."""
    env = gym.wrappers.TimeLimit(gym.wrappers.OrderEnforcing(suite.make_env("push_near")), 50)
    assert env.get_wrapper_attr("task_description") == "push the block towards the robot"
    vec = gym.vector.SyncVectorEnv([lambda: env])
    assert vec.call("task_description") == ("push the block towards the robot",)
    vec.close()


def test_env_factories_pickle():
    """lerobot-eval defaults to async envs: each factory is pickled into a forkserver worker."""
    import pickle

    from lerobot_anchors.envs.lerobot_env import _make_single

    suite = FetchGoalsEnv(task="push_left,lift_center").make_suite()
    clone = pickle.loads(pickle.dumps(suite))
    env = _make_single(clone, "lift_center")
    assert env.task_description == "lift the block above the centre of the table"
    env.close()


@pytest.mark.e2e
def test_async_vector_env_in_workers():
    """The async path end to end through LeRobot's make_env (0.6.1: its lazy async env; 0.7: its worker
    processes; spawns 2 forkserver workers: ~10-25 s)."""
    from lerobot.envs.factory import make_env

    tasks = ["push_left", "lift_center"]
    cfg = FetchGoalsEnv(task=",".join(tasks))
    envs = make_env(cfg, n_envs=2, use_async_envs=True)
    vec = task_env(envs, "fetch_goals", tasks, "lift_center")
    try:
        obs, _ = vec.reset(seed=[0, 0])
        assert list(vec.call("task_description")) == ["lift the block above the centre of the table"] * 2
        assert vec.call("_max_episode_steps")[0] == cfg.episode_length
        key = obs_key("environment_state")
        np.testing.assert_array_equal(obs[key][0], obs[key][1])
        obs, _, _, _, info = vec.step(np.zeros((2, 4), np.float32))
        assert "is_success" in info
    finally:
        for group in envs.values():
            for v in group.values():
                v.close()


def test_env_and_dataset_features_agree():
    from lerobot.envs.utils import env_to_policy_features
    from lerobot.utils.feature_utils import dataset_to_policy_features

    for kwargs in ({"task": "push_left,push_right,lift_center"}, {"obs_type": "pixels_agent_pos"}):
        cfg = FetchGoalsEnv(**kwargs)
        suite = cfg.make_suite()
        env_side = env_to_policy_features(cfg)
        data_side = dataset_to_policy_features(suite.features())
        assert env_side == data_side
        env = suite.make_env(suite.task_names()[0])
        obs, _ = env.reset(seed=0)
        assert obs["agent_pos"].shape == suite.features()["observation.state"]["shape"]
        assert obs["environment_state"].shape == suite.features()["observation.environment_state"]["shape"]
        assert all(v.dtype in (np.float32, np.uint8) for v in obs.values())
        names = suite.features()["observation.environment_state"]["names"]
        assert len(names) == obs["environment_state"].shape[0]
        env.close()


def test_pixels_hide_the_goal():
    """Images of two tasks from the same seed are pixel-identical: the target sphere is invisible."""
    suite = FetchGoalsSuite(tasks=["place_left_high", "place_right_high"], obs_type="pixels_agent_pos")
    a, b = (suite.make_env(t) for t in suite.task_names())
    oa, _ = a.reset(seed=2)
    ob, _ = b.reset(seed=2)
    assert oa["pixels"].shape == (84, 84, 3) and oa["pixels"].dtype == np.uint8
    assert oa["pixels"].std() > 10  # a real picture, not a blank frame
    np.testing.assert_array_equal(oa["pixels"], ob["pixels"])
    assert a.render().shape == (84, 84, 3)


def test_bad_arguments_name_the_fix():
    with pytest.raises(SuiteConfigError, match="allowed: push_left,push_right"):
        FetchGoalsEnv(task="push_left,push_up")
    with pytest.raises(SuiteConfigError, match="conditioning"):
        FetchGoalsEnv(conditioning="clip")
    with pytest.raises(SuiteConfigError, match="more than once"):
        FetchGoalsSuite(tasks=["push_left", "push_left"])
    with pytest.raises(SuiteConfigError, match="fetch_goals, metaworld_pairs|allowed"):
        make_suite("fetch_goal")
    assert SUITES["fetch_goals"] is FetchGoalsSuite


def test_onehot():
    np.testing.assert_array_equal(conditioning.onehot(["a", "b", "c"], "b"), [0, 1, 0])
    with pytest.raises(conditioning.ConditioningError, match="vocabulary"):
        conditioning.onehot(["a"], "z")


@pytest.mark.skipif(not conditioning.language_available(), reason="the [language] extra is not installed")
def test_language_embedding_matches_sentence_transformers():
    """Reference values from ``SentenceTransformer(model_dir).encode(..., normalize_embeddings=True)``
    (sentence-transformers 6.3.0, run once outside the venv)."""
    e_left = conditioning.language_embedding("push the block to the left")
    e_fl = conditioning.language_embedding("push the block away from the robot and to the left")
    e_lift = conditioning.language_embedding("lift the block above the centre of the table")
    assert e_left.shape == (conditioning.LANGUAGE_DIM,) and e_left.dtype == np.float32
    np.testing.assert_allclose(
        e_left[:6], [-0.004311, 0.03583, -0.070434, 0.032647, -0.014201, 0.03448], atol=2e-6
    )
    np.testing.assert_allclose(
        e_lift[:6], [-0.023703, 0.015971, -0.049788, -0.015679, -0.012891, 0.016792], atol=2e-6
    )
    assert float(e_left @ e_fl) == pytest.approx(0.768683, abs=1e-5)
    assert float(e_left @ e_lift) == pytest.approx(0.569725, abs=1e-5)

    cfg = FetchGoalsEnv(task="push_left,push_right", conditioning="language")
    assert cfg.features["environment_state"].shape == (BLOCK_STATE_DIM + conditioning.LANGUAGE_DIM,)
    env = cfg.make_suite().make_env("push_left")
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs["environment_state"][BLOCK_STATE_DIM:], e_left, atol=1e-6)
