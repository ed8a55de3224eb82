"""Push an exported buffer with LeRobot's own ``push_to_hub`` to a loopback fake hub, and load it back.

The fake hub and the routing of huggingface_hub to it are ``tests/hub_support.py``. The hub CLI as a real
process (``lerobot-anchors-buffer`` from a driver that routes the hub first) is the e2e test; the failure
and retry cases run the same ``main()`` in a forked child of the test process (``run_hub_forked``, the
integration tier: a real process pointed at the hub, no interpreter start); flag validation and the last
guard against local paths are in-process (unit).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
from hub_support import HUB_TOKEN, FakeHub, machine_markers, run_hub_cli, run_hub_forked

from lerobot_anchors.data.export import LOCAL_PROVENANCE_FILE, export_buffer, files_to_upload

REPO = "me/anchors_push"
BUFFER_CLI = "lerobot-anchors-buffer"


def _tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def export_root(tmp_path_factory) -> Path:
    from lerobot.datasets import LeRobotDataset

    base = tmp_path_factory.mktemp("push")
    feats = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (6,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    rng = np.random.default_rng(0)
    src = LeRobotDataset.create("local/src", fps=10, features=feats, root=base / "src", use_videos=False)
    for ep in range(4):
        for _ in range(25):
            frame = {k: rng.normal(size=f["shape"]).astype(np.float32) for k, f in feats.items()}
            src.add_frame({**frame, "task": ["push left", "push right"][ep // 2]})
        src.save_episode()
    src.finalize()
    src = LeRobotDataset("local/src", root=base / "src", video_backend="pyav")
    root = base / "buffer"
    export_buffer(
        src,
        [3, 4, 5, 60, 99],
        reasons=["anchor", "anchor", "random", "random", "episode"],
        scores=[0.1, 0.2, np.nan, np.nan, np.nan],
        repo_id=REPO,
        root=root,
        provenance={"policy_checkpoint": {"path": "/ckpt/000500/pretrained_model", "step": 500}},
        context_frames=(1, 3),
    )
    return root


@pytest.mark.e2e
def test_push_uploads_dataset_card_and_provenance_then_loads_back(tmp_path, export_root):
    """The hub CLI as users run it: a real ``lerobot-anchors-buffer`` process against the loopback hub."""
    before = _tree_digest(export_root)
    with FakeHub() as hub:
        res = run_hub_cli(
            tmp_path,
            hub,
            BUFFER_CLI,
            "--action=push",
            f"--root={export_root}",
            f"--repo_id={REPO}",
            "--private=true",
            "--branch=buffers",
        )
        assert res.returncode == 0, res.stderr[-3000:]
        assert f"{hub.url}/datasets/{REPO}/tree/buffers" in res.stdout
        assert hub.unknown == []
        # The repo is created as a private *dataset* repo under the namespace of the repo id.
        assert hub.created == [
            {"name": "anchors_push", "organization": "me", "visibility": "private", "type": "dataset"}
        ]
        # upload_folder's commit has the data, LeRobot's metadata and our provenance file ...
        folder = hub.commits[0]["paths"]
        for needed in (
            "data/chunk-000/file-000.parquet",
            "meta/info.json",
            "meta/stats.json",
            "meta/tasks.parquet",
            "meta/anchors_provenance.json",
        ):
            assert needed in folder, folder
        assert any(p.startswith("meta/episodes/") for p in folder)
        # ... byte for byte the local files.
        for rel in folder:
            if rel != "README.md":
                assert hub.files[rel] == (export_root / rel).read_bytes(), rel
        assert set(folder) == set(files_to_upload(export_root))
        prov = json.loads(hub.files["meta/anchors_provenance.json"])
        assert prov["policy_checkpoint"]["step"] == 500 and prov["counts"]["selected"] == 5
        # LeRobot's card push: tags + the provenance rendered into the description.
        card = hub.files["README.md"].decode()
        for tag in ("LeRobot", "lerobot-anchors", "memory-anchors"):
            assert f"- {tag}" in card
        assert '"by_reason"' in card and "content_hash" in card
        # The caller's absolute checkpoint path stayed on this machine, as did the local-only file.
        assert (
            "/ckpt/000500" not in card
            and "/ckpt/000500" not in hub.files["meta/anchors_provenance.json"].decode()
        )
        assert "anchors_local.json" not in hub.files and (export_root / "anchors_local.json").is_file()
        # The branch is created before the upload, both commits go to it, and the codebase tag points at it.
        assert [b[0] for b in hub.branches] == [f"/api/datasets/{REPO}/branch/buffers"]
        assert all(c["path"].endswith("/commit/buffers") for c in hub.commits) and len(hub.commits) == 2
        assert hub.tags == {"v3.0": "buffers"}
        assert ("POST", "/api/validate-yaml") in hub.requests

        # Load back from the (fake) hub into a fresh folder, through LeRobotDataset's own download.
        dl = tmp_path / "download"
        res = run_hub_cli(tmp_path, hub, BUFFER_CLI, "--action=inspect", f"--source={REPO}", f"--root={dl}")
        assert res.returncode == 0, res.stderr[-3000:]
        summary = json.loads(res.stdout)
        assert summary["selected_frames"] == 5
        assert summary["by_reason"] == {"anchor": 2, "episode": 1, "random": 2}
        assert summary["policy_checkpoint"]["step"] == 500
        assert (dl / "meta" / "anchors_provenance.json").read_bytes() == (
            export_root / "meta" / "anchors_provenance.json"
        ).read_bytes()
        assert (dl / "data/chunk-000/file-000.parquet").read_bytes() == (
            export_root / "data/chunk-000/file-000.parquet"
        ).read_bytes()
    assert _tree_digest(export_root) == before


@pytest.mark.integration
@pytest.mark.parametrize(("kind", "status"), [("preupload", 403), ("create", 500)])
def test_failed_push_names_repo_and_http_error_and_keeps_export(tmp_path, export_root, kind, status):
    before = _tree_digest(export_root)
    with FakeHub(fail={kind: status}) as hub:
        res = run_hub_forked(
            tmp_path, hub, BUFFER_CLI, "--action=push", f"--root={export_root}", f"--repo_id={REPO}"
        )
    assert res.returncode == 1, (res.stdout, res.stderr[-3000:])
    err = res.stderr
    assert f"'{REPO}'" in err
    assert f"HTTP {status}" in err
    assert f"fake hub refuses {kind}" in err
    assert "local export" in err and "unchanged" in err
    assert _tree_digest(export_root) == before
    if kind == "preupload":
        assert hub.created, "the repo was created before the upload failed"
        assert not hub.commits


def test_push_flags_are_validated_before_any_request(tmp_path, export_root, capsys, monkeypatch):
    from huggingface_hub import constants

    from lerobot_anchors.cli.buffer import main

    with FakeHub() as hub:
        # Any request that slipped through validation would land here (HfApi reads constants.ENDPOINT).
        monkeypatch.setattr(constants, "ENDPOINT", hub.url)
        assert main(["--action=push", f"--root={tmp_path / 'nope'}", f"--repo_id={REPO}"]) == 2
        assert "--root" in capsys.readouterr().err
        assert main(["--action=push", f"--root={export_root}", "--repo_id=no_namespace"]) == 2
        assert "--repo_id" in capsys.readouterr().err
        assert hub.requests == []


# ---- nothing private leaves the machine; a failed push is retried ------------------------------------


@pytest.fixture(scope="module")
def cli_export(tmp_path_factory):
    """A buffer exported by the CLI from a run dir full of local paths (as a trainer leaves it)."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_anchors.cli.buffer import main
    from lerobot_anchors.samplers.budget import Budget
    from lerobot_anchors.samplers.manifest import BufferManifest

    base = tmp_path_factory.mktemp("leak")
    feats = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    rng = np.random.default_rng(3)
    src_root = base / "datasets" / "src"
    src = LeRobotDataset.create("local/leak_src", fps=10, features=feats, root=src_root, use_videos=False)
    for _ep in range(2):
        for _ in range(20):
            src.add_frame(
                {**{k: rng.normal(size=f["shape"]).astype(np.float32) for k, f in feats.items()}, "task": "t"}
            )
        src.save_episode()
    src.finalize()
    run = base / "outputs" / "run"
    task = run / "continual/tasks/01_t"
    BufferManifest(
        indices=[2, 25], reasons=["anchor", "random"], scores=[0.4, np.nan], episode_ids=[0, 1],
        task_ids=[0, 0], sampler="anchor", seed=1, task_index=1, budget=Budget(2, "frames"),
    ).save(task / "buffer_manifest.json")  # fmt: skip
    pretrained = run / "checkpoints/000020/pretrained_model"
    DiffusionConfig(
        horizon=8, n_action_steps=4, n_obs_steps=2, device="cpu", push_to_hub=False
    ).save_pretrained(pretrained)
    (pretrained / "model.safetensors").write_bytes(b"weights")
    train_cfg = {
        "output_dir": str(run),
        "dataset": {"repo_id": "local/leak_src", "root": str(src_root)},
        "continual": {
            "sampler": "anchor",
            "datasets": [f"local/leak_src@{src_root}"],
            "buffer": {"budget": 2, "source": str(base / "old_buffer"), "push_repo_prefix": "me/buf"},
            "miner": {"k": 4, "cache_dir": str(base / "cache")},
            "note": f"data copied from {src_root} by hand",
        },
    }
    (pretrained / "train_config.json").write_text(json.dumps(train_cfg))
    (run / "checkpoints/last").symlink_to("000020")
    root = base / "exports" / "buf"
    cwd = os.getcwd()
    os.chdir(base)  # a distinctive working directory, as a user's shell would have
    try:
        rc = main(["--action=export", f"--run_dir={run}", "--task=1", f"--repo_id={REPO}", f"--root={root}"])
    finally:
        os.chdir(cwd)
    assert rc == 0
    return root, base


@pytest.mark.integration
def test_pushed_files_carry_no_local_path_and_a_failed_push_is_retried(tmp_path, cli_export):
    root, base = cli_export
    # Locally the facts are kept: the local-only file knows every path.
    local = json.loads((root / LOCAL_PROVENANCE_FILE).read_text())
    assert local["run_dir"] == str((base / "outputs/run").resolve())
    assert local["sources"][0]["root"] == str((base / "datasets/src").resolve())
    with FakeHub(fail={"commit": 500}) as hub:
        failed = run_hub_forked(tmp_path, hub, BUFFER_CLI, "--action=push", f"--root={root}", f"--repo_id={REPO}")
        assert failed.returncode == 1 and "HTTP 500" in failed.stderr and "Traceback" not in failed.stderr
        assert hub.created and not hub.files
        hub.fail.clear()  # the hub recovers: the same command again succeeds (create/branch/tag are idempotent)
        res = run_hub_forked(tmp_path, hub, BUFFER_CLI, "--action=push", f"--root={root}", f"--repo_id={REPO}")
        assert res.returncode == 0, res.stderr[-3000:]
        assert len(hub.created) == 2 and hub.tags == {"v3.0": "main"}
        received = dict(hub.files)
        assert LOCAL_PROVENANCE_FILE not in received
        assert {"meta/anchors_provenance.json", "README.md", "data/chunk-000/file-000.parquet"} <= set(
            received
        )
        markers = machine_markers(base, root, tmp_path, Path(base).parent, tmp_path.parent)
        for rel, data in received.items():
            text = data.decode("utf-8", errors="replace")
            for m in markers:
                assert m not in text, f"{rel} contains the local path fragment {m!r}"
        prov = json.loads(received["meta/anchors_provenance.json"])
        src = prov["sources"][0]
        assert src["repo_id"] == "local/leak_src" and src["content_hash"].startswith("sha256:")
        assert prov["policy_checkpoint"]["name"] == "000020" and prov["policy_checkpoint"]["sha256"]
        assert prov["continual"]["datasets"] == ["local/leak_src"]  # repo id kept, root dropped
        assert prov["continual"]["buffer"]["source"] is None and prov["continual"]["buffer"]["budget"] == 2
        assert prov["miner"] == {"k": 4, "cache_dir": None}
        assert "<local path>" in prov["continual"]["note"]
        # The hub token is in the environment of both pushes but in nothing they printed or uploaded.
        for out in (
            failed.stdout,
            failed.stderr,
            res.stdout,
            res.stderr,
            *(d.decode("latin-1") for d in received.values()),
        ):
            assert HUB_TOKEN not in out
    # Locally nothing changed, so the next push is byte-identical.
    assert json.loads((root / LOCAL_PROVENANCE_FILE).read_text()) == local


def test_push_refuses_an_export_that_names_a_local_path(tmp_path, export_root):
    """The last guard: a (hand-edited or old) export that names this machine's paths is not pushed."""
    import shutil

    from lerobot_anchors.data.export import BufferPushError, push_buffer

    copy = tmp_path / "old_export"
    shutil.copytree(export_root, copy)
    prov_path = copy / "meta" / "anchors_provenance.json"
    prov = json.loads(prov_path.read_text())
    prov["run_dir"] = str(tmp_path / "outputs" / "run")
    prov_path.write_text(json.dumps(prov))
    with pytest.raises(BufferPushError, match="anchors_provenance.json contains the local path"):
        push_buffer(copy, REPO)
