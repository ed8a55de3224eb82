"""Push an exported buffer with LeRobot's own ``push_to_hub`` to a loopback fake hub, and load it back.

The fake hub (stdlib ``http.server`` on 127.0.0.1, a free port) implements the calls huggingface_hub 1.x
makes for ``LeRobotDataset.push_to_hub`` (found by logging every request): ``POST /api/repos/create``,
``POST /api/{type}s/{repo}/preupload/{rev}`` (we answer "regular" so file bytes come inline in the
commit), ``POST .../commit/{rev}`` (ndjson), ``POST /api/validate-yaml`` (card check), ``POST .../branch``,
``DELETE``/``POST .../tag``; and, to load back, ``GET .../refs``, ``GET .../revision/{rev}``, ``GET .../tree/{rev}`` and
``GET|HEAD /datasets/{repo}/resolve/{rev}/{path}``.

The CLI runs in a subprocess with ``HF_ENDPOINT`` pointing at the fake hub. ``RepoCard.validate`` posts
to a hard-coded ``https://huggingface.co/api/validate-yaml``; the subprocess's driver routes that host
to the fake hub through huggingface_hub's ``set_client_factory``, and points every proxy variable at a
closed loopback port, so nothing ever leaves 127.0.0.1.
"""

from __future__ import annotations

import base64
import hashlib
import http.server
import json
import os
import subprocess
import sys
import textwrap
import threading
import urllib.parse
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np
import pytest

from lerobot_anchors.data.export import LOCAL_PROVENANCE_FILE, export_buffer, files_to_upload

REPO = "me/anchors_push"
SHA = "0123456789abcdef0123456789abcdef01234567"


def _git_oid(data: bytes) -> str:
    """Git blob id, what the hub reports as a regular file's ``oid`` / ``ETag``."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


class FakeHub:
    """A minimal in-memory Hugging Face Hub on 127.0.0.1. ``fail`` maps an endpoint kind to a status."""

    def __init__(self, fail: dict[str, int] | None = None):
        self.fail = dict(fail or {})
        self.requests: list[tuple[str, str]] = []
        self.created: list[dict] = []
        self.commits: list[dict] = []
        self.files: dict[str, bytes] = {}
        self.tags: dict[str, str] = {}
        self.branches: list[tuple[str, dict]] = []
        self.unknown: list[tuple[str, str]] = []
        hub = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # keep pytest output clean
                pass

            def _send(self, code: int, body: bytes = b"", ctype="application/json", headers=None):
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                for k, v in (headers or {}).items():
                    self.send_header(k, v)
                self.end_headers()
                if self.command != "HEAD":
                    self.wfile.write(body)

            def _json(self, code: int, obj, headers=None):
                self._send(code, json.dumps(obj).encode(), headers=headers)

            def _handle(self):
                n = int(self.headers.get("Content-Length") or 0)
                body = self.rfile.read(n) if n else b""
                path = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path)
                hub.requests.append((self.command, path))
                kind = hub._kind(self.command, path)
                if kind in hub.fail:
                    msg = f"fake hub refuses {kind}"
                    return self._json(hub.fail[kind], {"error": msg}, headers={"X-Error-Message": msg})
                return hub._route(self, kind, path, body)

            do_GET = do_POST = do_PUT = do_DELETE = do_HEAD = _handle

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()

    @staticmethod
    def _kind(method: str, path: str) -> str:
        if path == "/api/repos/create":
            return "create"
        if path == "/api/validate-yaml":
            return "validate"
        for kind in ("preupload", "commit", "branch", "tag", "refs", "revision", "tree", "resolve"):
            if f"/{kind}/" in path or path.endswith(f"/{kind}"):
                return kind
        return "other"

    def _route(self, h, kind: str, path: str, body: bytes):
        if kind == "create":
            payload = json.loads(body)
            self.created.append(payload)
            full = f"{payload.get('organization')}/{payload['name']}"
            return h._json(200, {"url": f"{self.url}/datasets/{full}", "name": full})
        if kind == "validate":
            return h._json(200, {})
        if kind == "preupload":
            files = json.loads(body)["files"]
            modes = [{"path": f["path"], "uploadMode": "regular", "shouldIgnore": False} for f in files]
            return h._json(200, {"files": modes, "commitOid": SHA})
        if kind == "commit":
            repo = path.split("/api/datasets/", 1)[1].split("/commit/", 1)[0]
            lines = [json.loads(line) for line in body.decode().splitlines() if line.strip()]
            header = next(x["value"] for x in lines if x["key"] == "header")
            paths = []
            for item in lines:
                if item["key"] == "file":
                    value = item["value"]
                    self.files[value["path"]] = base64.b64decode(value["content"])
                    paths.append(value["path"])
                elif item["key"] != "header":
                    self.unknown.append(("commit-item", item["key"]))
            self.commits.append({"summary": header.get("summary"), "paths": paths, "path": path})
            url = f"{self.url}/datasets/{repo}/commit/{SHA}"
            return h._json(200, {"commitOid": SHA, "commitUrl": url, "pullRequestUrl": None})
        if kind == "branch":
            self.branches.append((path, json.loads(body or b"{}")))
            return h._json(200, {})
        if kind == "tag":
            tag = path.rsplit("/", 1)[1]
            if h.command == "DELETE":
                if tag not in self.tags:
                    return h._json(404, {"error": "not found"}, headers={"X-Error-Code": "RevisionNotFound"})
                del self.tags[tag]
                return h._json(200, {})
            self.tags[json.loads(body)["tag"]] = tag
            return h._json(200, {})
        if kind == "refs":
            ref = {"name": "main", "ref": "refs/heads/main", "targetCommit": SHA}
            tags = [{"name": t, "ref": f"refs/tags/{t}", "targetCommit": SHA} for t in self.tags]
            return h._json(200, {"branches": [ref], "tags": tags, "converts": []})
        if kind == "revision":
            repo = path.split("/api/datasets/", 1)[1].split("/revision/", 1)[0]
            siblings = [{"rfilename": p, "size": len(b)} for p, b in sorted(self.files.items())]
            return h._json(200, {"id": repo, "sha": SHA, "siblings": siblings, "private": True})
        if kind == "tree":
            entries = [
                {"type": "file", "path": p, "size": len(b), "oid": _git_oid(b)}
                for p, b in sorted(self.files.items())
            ]
            return h._json(200, entries)
        if kind == "resolve":
            rel = path.split("/resolve/", 1)[1].split("/", 1)[1]
            if rel not in self.files:
                return h._json(404, {"error": "entry not found"}, headers={"X-Error-Code": "EntryNotFound"})
            data = self.files[rel]
            headers = {"X-Repo-Commit": SHA, "ETag": f'"{_git_oid(data)}"'}
            return h._send(200, data, ctype="application/octet-stream", headers=headers)
        self.unknown.append((h.command, path))
        return h._json(404, {"error": f"fake hub has no route for {h.command} {path}"})


DRIVER = textwrap.dedent(
    """
    import os, sys
    import httpx
    from huggingface_hub.utils import _http

    PORT = int(os.environ["FAKE_HUB_PORT"])

    class Loopback(httpx.BaseTransport):
        # RepoCard.validate() posts to a hard-coded https://huggingface.co: serve it from the fake hub.
        def __init__(self):
            self.inner = httpx.HTTPTransport()

        def handle_request(self, request):
            request.url = request.url.copy_with(scheme="http", host="127.0.0.1", port=PORT)
            return self.inner.handle_request(request)

    def factory():
        return httpx.Client(
            event_hooks={"request": [_http.hf_request_event_hook]},
            follow_redirects=True,
            timeout=30,
            mounts={"https://huggingface.co": Loopback()},
        )

    _http.set_client_factory(factory)
    from lerobot_anchors.cli.buffer import main

    sys.exit(main(sys.argv[1:]))
    """
)


def _run_cli(tmp_path: Path, hub: FakeHub, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    dead = "http://127.0.0.1:9"  # discard port: anything that escapes the mounts fails locally
    env = {
        **os.environ,
        "HF_ENDPOINT": hub.url,
        "HF_TOKEN": "hf_fake_token_for_tests",
        "HF_HUB_DISABLE_TELEMETRY": "1",
        "HF_HUB_DISABLE_XET": "1",
        "HF_HOME": str(tmp_path / "hf_home"),
        "HF_LEROBOT_HOME": str(tmp_path / "lerobot_home"),
        "FAKE_HUB_PORT": str(hub.port),
        "HTTPS_PROXY": dead,
        "HTTP_PROXY": dead,
        "ALL_PROXY": dead,
        "NO_PROXY": "127.0.0.1,localhost",
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
    }
    env.pop("HF_HUB_OFFLINE", None)
    return subprocess.run(
        [sys.executable, str(driver), *args], env=env, capture_output=True, text=True, timeout=timeout
    )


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


def test_push_uploads_dataset_card_and_provenance_then_loads_back(tmp_path, export_root):
    before = _tree_digest(export_root)
    with FakeHub() as hub:
        res = _run_cli(
            tmp_path,
            hub,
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
        res = _run_cli(tmp_path, hub, "--action=inspect", f"--source={REPO}", f"--root={dl}")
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


@pytest.mark.parametrize(("kind", "status"), [("preupload", 403), ("create", 500)])
def test_failed_push_names_repo_and_http_error_and_keeps_export(tmp_path, export_root, kind, status):
    before = _tree_digest(export_root)
    with FakeHub(fail={kind: status}) as hub:
        res = _run_cli(tmp_path, hub, "--action=push", f"--root={export_root}", f"--repo_id={REPO}")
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


def _machine_markers(*extra: Path) -> list[str]:
    import getpass
    import tempfile

    markers = {os.getcwd(), os.path.expanduser("~"), tempfile.gettempdir(), *(str(p) for p in extra)}
    user = getpass.getuser()
    markers |= {f"/{user}/", f"-of-{user}", f"\\{user}\\"}  # the user name inside any path
    return sorted(m for m in markers if len(m) > 1)


def test_pushed_files_carry_no_local_path_and_a_failed_push_is_retried(tmp_path, cli_export):
    root, base = cli_export
    # Locally the facts are kept: the local-only file knows every path.
    local = json.loads((root / LOCAL_PROVENANCE_FILE).read_text())
    assert local["run_dir"] == str((base / "outputs/run").resolve())
    assert local["sources"][0]["root"] == str((base / "datasets/src").resolve())
    with FakeHub(fail={"commit": 500}) as hub:
        failed = _run_cli(tmp_path, hub, "--action=push", f"--root={root}", f"--repo_id={REPO}")
        assert failed.returncode == 1 and "HTTP 500" in failed.stderr and "Traceback" not in failed.stderr
        assert hub.created and not hub.files
        hub.fail.clear()  # the hub recovers: the same command again succeeds (create/branch/tag are idempotent)
        res = _run_cli(tmp_path, hub, "--action=push", f"--root={root}", f"--repo_id={REPO}")
        assert res.returncode == 0, res.stderr[-3000:]
        assert len(hub.created) == 2 and hub.tags == {"v3.0": "main"}
        received = dict(hub.files)
        assert LOCAL_PROVENANCE_FILE not in received
        assert {"meta/anchors_provenance.json", "README.md", "data/chunk-000/file-000.parquet"} <= set(
            received
        )
        markers = _machine_markers(base, root, tmp_path, Path(base).parent, tmp_path.parent)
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
            assert "hf_fake_token_for_tests" not in out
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
