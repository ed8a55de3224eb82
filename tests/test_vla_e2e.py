"""End to end with the flow-matching VLAs: tiny random-weight SmolVLA / pi0 / pi0.5, a two-task camera dataset
from the fetch_goals experts, evaluation in the MuJoCo env. Integration tier: every run is in-process.

* SmolVLA + ``anchor`` runs as users run it, through ``lerobot-train --continual.*`` (its ``main()`` in this
  process, ``support.run_main``: LeRobot's own entry with the plugin's override). SmolVLA reads its VLM
  config and tokenizer from ``--policy.vlm_model_name``, which may be a local folder (``vla_helpers``).
* pi0 / pi0.5 (``anchor``) and SmolVLA + ``mir`` / ``random`` run through ``lerobot-continual-train``'s
  ``main()`` in this process (the same draccus parsing, validation and run): pi0 and pi0.5 can only be
  built tiny with the monkeypatches of ``vla_helpers.tiny_paligemma``, which must not leave the test
  process. Their tokenizer comes from a local Hugging Face cache under pi0's hard-coded name (LeRobot
  0.6.1) or from ``--policy.text_tokenizer_name=<folder>`` (LeRobot 0.7).

The one ``lerobot-train --continual.*`` process of the suite is tests/test_registry.py's (e2e tier).
Tiny sizes everywhere (32 px camera, chunk 8, 4 Euler steps, 4 steps per task, batch 4, one eval episode
of 8 steps): this checks wiring and bookkeeping, not learning.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers")
pytest.importorskip("num2words")
pytest.importorskip("scipy")

import vla_helpers as H  # noqa: E402
from support import TRACKING_OFF, run_main  # noqa: E402

from lerobot_anchors.samplers import BufferManifest  # noqa: E402

pytestmark = pytest.mark.integration

SHORT = ["push_left", "push_right"]
TASKS = ["push the block to the left", "push the block to the right"]
REPO = "local/fg_cam"
IMAGE = 32
STEPS, BATCH, REPLAY = 4, 4, 2  # replay_share 0.5 of batch 4: 2 replayed frames per step
PALIGEMMA = "google/paligemma-3b-pt-224"


def read(path: Path):
    return json.loads(path.read_text())


def task_dirs(out: Path) -> list[Path]:
    return sorted((out / "continual" / "tasks").iterdir())


# ----------------------------------------------------------------------------------------------------------
# fixtures: one camera dataset and one set of local model/tokenizer files for the module
# ----------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def camera_dataset(tmp_path_factory) -> tuple[str, Path]:
    """2 fetch_goals tasks x 2 expert demos with a 32 px camera (``obs_type=pixels_agent_pos``)."""
    from lerobot_anchors.data.generate import generate_dataset
    from lerobot_anchors.envs.common import make_suite

    root = tmp_path_factory.mktemp("fg_cam") / "ds"
    suite = make_suite("fetch_goals", tasks=SHORT, obs_type="pixels_agent_pos", image_size=IMAGE)
    generate_dataset(
        suite, SHORT, episodes_per_task=2, repo_id=REPO, root=root, seed=0, hold_steps=2, progress=False
    )
    return REPO, root


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> Path:
    """Local files: the tiny SmolVLM folder, a PaliGemma-named tokenizer folder and a hub cache holding it."""
    root = tmp_path_factory.mktemp("vla_e2e_assets")
    H.make_smolvlm_folder(root / "smolvlm")
    H.paligemma_tokenizer_folder(root)
    H.cache_paligemma_tokenizer(root / "hub", PALIGEMMA)
    return root


def policy_flags(policy_type: str, assets: Path) -> list[str]:
    """Tiny ``--policy.*`` flags; pi0/pi0.5 are tiny only inside ``vla_helpers.tiny_paligemma``."""
    common = [
        f"--policy.type={policy_type}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--policy.chunk_size={H.CHUNK}",
        f"--policy.n_action_steps={H.CHUNK}",
        "--policy.max_state_dim=16",  # fetch_goals' agent_pos has 10 dims, the action 4: padding is exercised
        "--policy.max_action_dim=8",
    ]
    if policy_type == "smolvla":
        return [
            *common,
            f"--policy.vlm_model_name={assets / 'smolvlm'}",
            "--policy.load_vlm_weights=false",
            "--policy.num_vlm_layers=4",
            "--policy.resize_imgs_with_padding=[64,64]",
            "--policy.tokenizer_max_length=32",
            "--policy.num_steps=4",
        ]
    flags = [
        *common,
        f"--policy.image_resolution=[{IMAGE},{IMAGE}]",
        "--policy.num_inference_steps=4",
        f"--policy.tokenizer_max_length={24 if policy_type == 'pi0' else 48}",
    ]
    if policy_type == "pi05":
        # pi0.5's default QUANTILES normalisation from a 26-frame dataset's quantiles blows the values up
        # (vla_helpers.make_config); MIN_MAX keeps the state in [-1, 1] for the prompt's 256 bins.
        flags.append(
            '--policy.normalization_mapping={"VISUAL": "IDENTITY", "STATE": "MIN_MAX", "ACTION": "MEAN_STD"}'
        )
    if _has_tokenizer_field(policy_type):  # LeRobot 0.7: the tokenizer is a config field
        flags.append(f"--policy.text_tokenizer_name={H.paligemma_tokenizer_folder(assets)}")
    return flags


def _has_tokenizer_field(policy_type: str) -> bool:
    import importlib

    module = importlib.import_module(f"lerobot.policies.{policy_type}.configuration_{policy_type}")
    cls = {"pi0": "PI0Config", "pi05": "PI05Config"}[policy_type]
    return "text_tokenizer_name" in {f.name for f in dataclasses.fields(getattr(module, cls))}


def run_flags(
    dataset, out: Path, policy_type: str, sampler: str, assets: Path, *, evaluate=True
) -> list[str]:
    repo_id, root = dataset
    flags = [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        "--dataset.use_imagenet_stats=false",
        *policy_flags(policy_type, assets),
        "--env.type=fetch_goals",
        f"--env.task={','.join(SHORT)}",
        "--env.obs_type=pixels_agent_pos",
        f"--env.image_size={IMAGE}",
        "--env.episode_length=8",
        f"--continual.sampler={sampler}",
        f"--continual.tasks=[{','.join(TASKS)}]",
        f"--continual.steps_per_task={STEPS}",
        "--continual.eval.n_episodes=1",
        "--continual.eval.batch_size=1",
        "--continual.buffer.budget=0.4",
        "--continual.miner.k=3",
        f"--batch_size={BATCH}",
        "--log_freq=0",
        "--seed=7",
        f"--output_dir={out}",
        *TRACKING_OFF,
    ]
    if not evaluate:
        flags.append("--continual.eval.enable=false")
    return flags


def run_in_process(monkeypatch, flags: list[str], assets: Path, policy_type: str) -> None:
    """``lerobot-continual-train <flags>`` in this process (``support.run_main``: argv as the console script)."""
    import contextlib

    import huggingface_hub.constants

    # pi0/pi0.5 on LeRobot 0.6.1 load the tokenizer by its hub name: resolve it from the local cache, as
    # HF_HUB_CACHE=<dir> would for a subprocess (transformers reads the constant at call time).
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(assets / "hub"))
    tiny = H.tiny_paligemma(policy_type) if policy_type in ("pi0", "pi05") else contextlib.nullcontext()
    with tiny:
        res = run_main("lerobot-continual-train", *flags)
    assert res.returncode == 0, f"lerobot-continual-train exited {res.returncode}:\n{res.stderr[-4000:]}"


# ----------------------------------------------------------------------------------------------------------
# shared checks
# ----------------------------------------------------------------------------------------------------------
def check_matrices(out: Path, evaluated: bool = True) -> None:
    cdir = out / "continual"
    assert read(cdir / "metrics.json")["complete"] is True
    loss = np.array(
        [[np.nan if v is None else v for v in row] for row in read(cdir / "loss_matrix.json")["matrix"]]
    )
    assert loss.shape == (2, 2) and np.isfinite(np.diag(loss)).all() and np.isfinite(loss[0, 1])
    if not evaluated:
        return
    sm = read(cdir / "success_matrix.json")
    assert sm["tasks"] == TASKS
    c = np.array([[np.nan if v is None else v for v in row] for row in sm["matrix"]], dtype=float)
    assert c.shape == (2, 2) and not np.isnan(c[:, 1]).any() and not np.isnan(c[0, 0]) and np.isnan(c[1, 0])
    assert ((c[~np.isnan(c)] >= 0) & (c[~np.isnan(c)] <= 1)).all()
    for d in task_dirs(out):
        assert len(read(d / "eval.json")) > 0


def check_replay(out: Path) -> tuple[BufferManifest, np.ndarray]:
    """Task 1's buffer holds task-0 frames only, and every step replayed REPLAY of them."""
    d0, d1 = task_dirs(out)
    assert len(BufferManifest.load(d0 / "buffer_manifest.json")) == 0
    m = BufferManifest.load(d1 / "buffer_manifest.json")
    assert len(m) > 0 and len(set(m.indices.tolist())) == len(m) and set(m.task_ids.tolist()) == {0}
    rc = read(d1 / "replay_counts.json")
    assert rc["indices"] == m.indices.tolist()
    counts = np.asarray(rc["counts"])
    assert counts.sum() == STEPS * REPLAY and (counts >= 0).all()
    return m, counts


def check_mining(out: Path, latent_dim: int) -> dict:
    """Mined at boundary 1 with the VLA default step-2 rule, latents of the adapter's size in the cache."""
    d1 = task_dirs(out)[1]
    report = read(d1 / "mining_report.json")
    assert report["n_old"] > 0 and report["n_new"] > 0 and report["top_anchors"]
    assert all(a["task"] == TASKS[0] for a in report["top_anchors"])
    assert report["summary"]["disagreement_rule"] == "top_share"  # the VLA default, no held-out data needed
    assert "top_share" in report["thresholds"]
    dis = np.asarray(report["new_disagreement"], dtype=float)
    assert dis.shape == (report["n_new"],) and np.isfinite(dis).all() and (dis > 0).all()
    assert (d1 / "latent_pca.png").stat().st_size > 0
    latents = [np.load(p) for p in sorted((out / "latent_cache").rglob("*.latents.npy"))]
    assert latents and all(x.shape[1] == latent_dim and np.isfinite(x).all() for x in latents)
    assert sum(len(x) for x in latents) == report["n_old"]  # the old task's frames, encoded once
    manifest = BufferManifest.load(d1 / "buffer_manifest.json")
    assert "anchor" in set(manifest.reasons.tolist())
    return report


def latent_dim(policy_type: str, width: int = 64) -> int:
    """The adapters' latent layout (docs/policies.md) for one camera, tiny widths."""
    if policy_type == "smolvla":
        return 3 * width  # camera, language, prefix state token
    if policy_type == "pi0":
        return 2 * width + width  # camera, language, then the expert's state token (expert width 64 here)
    return 2 * width  # pi0.5: camera, language (the state is in the prompt)


# ----------------------------------------------------------------------------------------------------------
# tests
# ----------------------------------------------------------------------------------------------------------
def test_lerobot_train_smolvla_anchor_end_to_end(camera_dataset, assets, tmp_path):
    """``lerobot-train --policy.type=smolvla --continual.sampler=anchor`` (in-process): mines, replays,
    writes every artifact."""
    out = tmp_path / "run"
    res = run_main("lerobot-train", *run_flags(camera_dataset, out, "smolvla", "anchor", assets))
    assert res.returncode == 0, res.stderr[-4000:]
    cdir = out / "continual"
    cfg = read(cdir / "config.json")
    assert cfg["continual"]["sampler"] == "anchor" and cfg["policy"]["type"] == "smolvla"
    check_matrices(out)
    manifest, counts = check_replay(out)
    check_mining(out, latent_dim("smolvla"))
    assert (task_dirs(out)[1] / "buffer_stats.json").exists()
    for png in ("success_matrix.png", "task_curves.png", "delta_histogram.png"):
        assert (cdir / "plots" / png).stat().st_size > 0
    named = sorted(p.name for p in (out / "checkpoints").glob("task_*"))
    assert named == ["task_00_push_the_block_to_the_left", "task_01_push_the_block_to_the_right"]
    ckpt = out / "checkpoints" / named[1] / "pretrained_model"
    assert read(ckpt / "config.json")["type"] == "smolvla"
    assert (ckpt / "model.safetensors").stat().st_size > 0 and (ckpt / "policy_preprocessor.json").exists()


@pytest.mark.parametrize("policy_type", ["pi0", "pi05"])
def test_pi0_family_anchor_end_to_end_in_process(policy_type, camera_dataset, assets, tmp_path, monkeypatch):
    out = tmp_path / "run"
    run_in_process(
        monkeypatch, run_flags(camera_dataset, out, policy_type, "anchor", assets), assets, policy_type
    )
    assert read(out / "continual" / "config.json")["policy"]["type"] == policy_type
    check_matrices(out)
    check_replay(out)
    check_mining(out, latent_dim(policy_type))


@pytest.mark.parametrize("sampler", ["mir", "random"])
def test_smolvla_mir_and_random_end_to_end_in_process(sampler, camera_dataset, assets, tmp_path, monkeypatch):
    """MIR picks each step's replay frames by the adapter's noise-controlled per-frame loss; ``random`` (a
    plain sampler) needs no adapter at all. Both over a RandER buffer, evaluation off (the anchor tests
    cover it)."""
    out = tmp_path / "run"
    flags = run_flags(camera_dataset, out, "smolvla", sampler, assets, evaluate=False)
    if sampler == "mir":
        flags.append("--continual.mir.candidates=3")
    run_in_process(monkeypatch, flags, assets, "smolvla")
    check_matrices(out, evaluated=False)
    manifest, counts = check_replay(out)
    assert set(manifest.reasons.tolist()) == {"random"}  # RandER's buffer; MIR selects per step from it
    assert not (task_dirs(out)[1] / "mining_report.json").exists()
