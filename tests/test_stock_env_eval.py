"""A continual run evaluated on one of LeRobot's *own* env types (issue 16: "LIBERO-Goal through LeRobot's
own ``libero`` env type ... or, if it cannot be installed offline, its ``metaworld``").

LIBERO cannot be run offline here: ``hf-libero`` installs from PyPI, but its scene assets (meshes and
textures) come only from the Hugging Face Hub (``lerobot/libero-assets``) on first use, and no PyPI package
ships them (docs/libero.md). So this test uses LeRobot's stock ``--env.type=metaworld`` (MetaWorld 3.0.0 is
in the dev venvs) through the same code path the ``libero`` type takes: a dataset in that env's own feature
format (``observation.image`` 480x480 RGB, ``observation.state`` 4, ``action`` 4), recorded by rolling out
LeRobot's own ``MetaworldEnv`` and written with ``LeRobotDataset``'s writer, its task string the env's
``task_description``; a continual run on it with ``--env.type=metaworld``; its task checkpoint evaluated with
``eval/rollout.py`` (task text -> env task by ``match_tasks_to_env``, LeRobot's ``eval_policy_all``).

Cost: LeRobot's Meta-World env renders 480x480 on every step (software EGL here: ~0.3-1 s a step on this
loaded 2-core machine) and always runs 500 steps, so the rollouts are capped at a few steps
(``max_episode_steps``, LeRobot 0.7's ``--eval.max_episode_steps``). What is asserted is the plumbing (the
env task found by its text, one episode per task, the checkpoint loaded with its processors), not success.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from support import TINY_POLICY, run_main

needs_metaworld = pytest.mark.skipif(
    importlib.util.find_spec("metaworld") is None,
    reason="metaworld is not installed (pip install 'lerobot[metaworld]'): LeRobot's metaworld env needs it",
)

STOCK_TASK = "reach-v3"
REPO = "local/metaworld_stock"
EPISODES, FRAMES = 2, 4
EVAL_STEPS = 2  # rollout cap (the env's own length is 500 steps)
# A camera diffusion policy sized for the stock 480x480 frames: resized to 64 px inside the policy, ResNet-18
# from scratch (no hub), group norm (batches of 2).
STOCK_CAMERA_POLICY = [
    *TINY_POLICY,
    "--policy.resize_shape=[64,64]",
    "--policy.crop_shape=null",
    "--policy.pretrained_backbone_weights=null",
    "--policy.use_group_norm=true",
    "--policy.spatial_softmax_num_keypoints=8",
]


def _stock_metaworld_env_cls():
    """LeRobot's own Meta-World gym env: ``lerobot.envs.metaworld`` (0.6) / ``lerobot.sim.integrations`` (0.7)."""
    try:
        from lerobot.sim.integrations.metaworld import MetaworldEnv
    except ImportError:
        from lerobot.envs.metaworld import MetaworldEnv
    return MetaworldEnv


@pytest.fixture(scope="module")
def stock_dataset(tmp_path_factory) -> tuple[Path, str]:
    """A few random-action episodes recorded in LeRobot's ``MetaworldEnv``, in its feature format."""
    from lerobot.datasets import LeRobotDataset

    from lerobot_anchors.envs.sim_fixes import patch_metaworld_mocap_welds

    patch_metaworld_mocap_welds()
    env = _stock_metaworld_env_cls()(task=STOCK_TASK, obs_type="pixels_agent_pos")
    obs, _ = env.reset(seed=0)
    h, w, c = obs["pixels"].shape
    features = {
        "observation.image": {"dtype": "image", "shape": (h, w, c), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "action": {"dtype": "float32", "shape": (4,), "names": None},
    }
    root = tmp_path_factory.mktemp("stock") / "metaworld"
    ds = LeRobotDataset.create(REPO, fps=80, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for ep in range(EPISODES):
        if ep:
            obs, _ = env.reset(seed=ep)
        for _ in range(FRAMES):
            action = rng.uniform(-1, 1, size=4).astype(np.float32)
            ds.add_frame(
                {
                    "observation.image": obs["pixels"],
                    "observation.state": np.asarray(obs["agent_pos"], np.float32),
                    "action": action,
                    "task": env.task_description,
                }
            )
            obs, *_ = env.step(action)
        ds.save_episode()
    ds.finalize()
    description = env.task_description
    env.close()
    return root, description


def test_episode_cap_reaches_both_lerobot_eval_apis():
    """0.7's ``eval_policy_all(max_episode_steps=)`` gets the cap as an argument; for 0.6.1's (no such
    argument) the in-process envs' ``_max_episode_steps``, which its rollout reads, is lowered instead."""
    import gymnasium as gym

    from lerobot_anchors.eval.rollout import _episode_cap_kwargs

    def eval_07(envs, max_episode_steps=None):  # the two signatures, reduced to what is inspected
        return None

    def eval_06(envs):
        return None

    vec = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")])
    envs = {"cartpole": {0: vec}}
    assert _episode_cap_kwargs(eval_07, envs, 7) == {"max_episode_steps": 7}
    assert _episode_cap_kwargs(eval_06, envs, None) == {}
    assert vec.call("_max_episode_steps") == (500,)  # untouched so far
    assert _episode_cap_kwargs(eval_06, envs, 7) == {}
    assert vec.call("_max_episode_steps") == (7,)
    assert _episode_cap_kwargs(eval_06, envs, 900) == {}  # never raised above the env's own length
    assert vec.call("_max_episode_steps") == (7,)
    vec.close()


@needs_metaworld
@pytest.mark.integration
def test_continual_checkpoint_evaluates_on_lerobots_own_metaworld_env(stock_dataset, tmp_path):
    """``--env.type=metaworld`` run (LeRobot's type, not ours; ``lerobot-continual-train`` in-process),
    then its task-0 checkpoint on that env."""
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.envs.configs import EnvConfig

    from lerobot_anchors.api import load_policy
    from lerobot_anchors.eval.rollout import discover_env_tasks, evaluate_tasks, match_tasks_to_env

    root, description = stock_dataset
    out = tmp_path / "run"
    res = run_main(
        "lerobot-continual-train",
        f"--dataset.repo_id={REPO}",
        f"--dataset.root={root}",
        "--dataset.use_imagenet_stats=false",
        *STOCK_CAMERA_POLICY,
        "--env.type=metaworld",
        f"--env.task={STOCK_TASK}",
        f"--continual.tasks=[{description}]",
        "--continual.sampler=none",
        "--continual.eval.enable=false",  # evaluated below, with a rollout cap
        "--continual.eval.heldout_loss=false",
        "--continual.steps_per_task=2",
        "--batch_size=2",
        "--log_freq=0",
        "--seed=3",
        f"--output_dir={out}",
    )
    assert res.returncode == 0, res.stderr[-4000:]
    assert json.loads((out / "continual" / "metrics.json").read_text())["complete"] is True
    ckpts = sorted((out / "checkpoints").glob("task_00_*/pretrained_model"))
    assert len(ckpts) == 1, sorted(p.name for p in (out / "checkpoints").iterdir())

    env_cfg = EnvConfig.get_choice_class("metaworld")(task=STOCK_TASK)
    env_tasks = discover_env_tasks(env_cfg)
    assert description in env_tasks  # the dataset's task string is the env's own description
    with pytest.raises(ValueError, match="--env.type=metaworld has no task whose description matches"):
        match_tasks_to_env([description, "push the puck somewhere"], env_tasks, "metaworld")
    task_map = match_tasks_to_env([description], env_tasks, "metaworld")

    policy, pre, post = load_policy(ckpts[0], LeRobotDatasetMetadata(REPO, root=root))
    policy.eval()
    res = evaluate_tasks(
        policy,
        env_cfg,
        policy.config,
        [description],
        task_map,
        preprocessor=pre,
        postprocessor=post,
        n_episodes=1,
        batch_size=1,
        seed=0,
        max_episode_steps=EVAL_STEPS,
    )
    assert set(res) == {description}
    assert len(res[description]["successes"]) == 1
    assert res[description]["success"] in (0.0, 1.0)
