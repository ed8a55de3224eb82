"""The loopback Hugging Face Hub the tests push to, and how a pushing run is pointed at it.

``FakeHub`` (stdlib ``http.server`` on 127.0.0.1, a free port) implements the calls huggingface_hub 1.x
makes for ``LeRobotDataset.push_to_hub`` and the trainer's checkpoint pushes (found by logging every
request): ``POST /api/repos/create``, ``POST /api/{type}s/{repo}/preupload/{rev}`` (we answer "regular" so
file bytes come inline in the commit), ``POST .../commit/{rev}`` (ndjson), ``POST /api/validate-yaml`` (card
check), ``POST .../branch``, ``DELETE``/``POST .../tag``; and, to load back, ``GET .../refs``,
``GET .../revision/{rev}``, ``GET .../tree/{rev}`` and ``GET|HEAD /datasets/{repo}/resolve/{rev}/{path}``.

Pointing a run at it: huggingface_hub reads ``HF_ENDPOINT``, ``HF_HUB_OFFLINE``, ``HF_HOME``, ... into
``huggingface_hub.constants`` once, at import, and ``RepoCard.validate`` posts to a hard-coded
``https://huggingface.co``. :func:`route_to_hub` re-reads those constants from the environment and mounts
that host on the fake hub through huggingface_hub's ``set_client_factory``. It runs where the pushing code
runs, never in the test process:

* in a forked child (:func:`run_hub_forked`, the integration tier): the child inherited the test
  process's constants (offline, the real endpoint), so ``support.run_forked(..., before=route_to_hub)``;
* in a process started from :func:`driver_script` (:func:`run_hub_cli`, the e2e tier).

Every proxy variable points at a closed loopback port (:data:`DEAD`), so anything that escapes the mounts
fails locally: nothing ever leaves 127.0.0.1.
"""

from __future__ import annotations

import base64
import hashlib
import http.server
import json
import os
import sys
import threading
import urllib.parse
from pathlib import Path

from support import CONSOLE_SCRIPTS, CliResult, cli_env, run_forked

HUB_TOKEN = "hf_fake_token_for_tests"
DEAD = "http://127.0.0.1:9"  # the discard port: a request routed here fails at once, locally
SHA = "0123456789abcdef0123456789abcdef01234567"
TESTS_DIR = Path(__file__).resolve().parent


def _git_oid(data: bytes) -> str:
    """Git blob id, what the hub reports as a regular file's ``oid`` / ``ETag``."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


class FakeHub:
    """A minimal in-memory Hugging Face Hub on 127.0.0.1 (a context manager: serves inside ``with``).

    ``fail`` maps an endpoint kind (``create``, ``preupload``, ``commit``, ...: ``_kind``) to the HTTP status
    it answers with; ``files``/``commits``/``created``/``tags``/``branches`` record what it received.
    """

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


class ModelHub(FakeHub):
    """The fake hub taking model-repo commits too (``FakeHub`` routes dataset repos only): the trainer's
    ``--save_checkpoint_to_hub`` / ``--policy.push_to_hub`` pushes."""

    def _route(self, h, kind, path, body):
        if kind == "commit" and "/api/models/" in path:
            path = path.replace("/api/models/", "/api/datasets/", 1)
        return super()._route(h, kind, path, body)


# --------------------------------------------------------------------------------------------------------
# Pointing a run at the hub
# --------------------------------------------------------------------------------------------------------
def hub_env(tmp: Path, hub: FakeHub | None, **overrides: str | None) -> dict[str, str]:
    """The environment of a run that talks to ``hub``: ``support.cli_env`` online, ``HF_ENDPOINT`` at the
    hub, a fake token, a fresh ``HF_HOME`` under ``tmp``, every proxy at :data:`DEAD`; then ``overrides``.

    ``hub=None``: offline as every test (``cli_env``), the routing of :func:`route_to_hub` at :data:`DEAD`.
    """
    if hub is None:
        return cli_env(**overrides)
    return cli_env(
        HF_HUB_OFFLINE=None,
        HF_ENDPOINT=hub.url,
        HF_TOKEN=HUB_TOKEN,
        HF_HUB_DISABLE_TELEMETRY="1",
        HF_HUB_DISABLE_XET="1",
        HF_HOME=str(tmp / "hf_home"),
        HF_LEROBOT_HOME=str(tmp / "lerobot_home"),
        FAKE_HUB_PORT=str(hub.port),
        HTTPS_PROXY=DEAD,
        HTTP_PROXY=DEAD,
        ALL_PROXY=DEAD,
        NO_PROXY="127.0.0.1,localhost",
        **overrides,
    )


def route_to_hub() -> None:
    """Point this process's huggingface_hub at the fake hub of ``$FAKE_HUB_PORT`` (:data:`DEAD` without).

    Re-reads ``huggingface_hub.constants`` from ``os.environ`` (``HF_ENDPOINT``, ``HF_HUB_OFFLINE``,
    ``HF_HOME``, ...: read once at import, so a forked child still has its parent's) and serves the
    hard-coded ``https://huggingface.co`` (``RepoCard.validate``) from the fake hub too. For a forked child
    (``support.run_forked(before=route_to_hub)``) or a driver process; it changes the process for good.
    """
    import importlib

    import httpx
    from huggingface_hub import constants
    from huggingface_hub.utils import _http

    importlib.reload(constants)
    port = int(os.environ.get("FAKE_HUB_PORT", "9"))

    class Loopback(httpx.BaseTransport):
        """Every request to the mounted host goes to 127.0.0.1:<port> over plain HTTP."""

        def __init__(self) -> None:
            self.inner = httpx.HTTPTransport()

        def handle_request(self, request):
            request.url = request.url.copy_with(scheme="http", host="127.0.0.1", port=port)
            return self.inner.handle_request(request)

    def factory() -> httpx.Client:
        return httpx.Client(
            event_hooks={"request": [_http.hf_request_event_hook]},
            follow_redirects=True,
            timeout=30,
            mounts={"https://huggingface.co": Loopback()},
        )

    _http.set_client_factory(factory)


def driver_script(name: str) -> str:
    """A Python program that is console script ``name`` with :func:`route_to_hub` applied first (e2e)."""
    module, _, attr = CONSOLE_SCRIPTS[name].partition(":")
    return (
        "import sys\n"
        f"sys.path.insert(0, {str(TESTS_DIR)!r})\n"
        "import hub_support\n"
        "hub_support.route_to_hub()\n"
        f"from {module} import {attr} as main\n"
        f"sys.argv[0] = {name!r}\n"
        "sys.exit(main())\n"
    )


def write_driver(folder: Path, name: str) -> Path:
    """:func:`driver_script` ``name`` as ``<folder>/<name>_hub_driver.py`` (written once)."""
    path = Path(folder) / f"{name.replace('-', '_')}_hub_driver.py"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(driver_script(name))
    return path


def run_hub_cli(
    tmp: Path, hub: FakeHub | None, name: str, *args: str, timeout: float = 300, prefix=(), **env: str | None
) -> CliResult:
    """Console script ``name`` as a real process pointed at ``hub`` (the e2e tier only). ``prefix``: a
    command the process runs under, e.g. ``["nice", "-n", "5"]``; ``env``: extra variables."""
    import subprocess

    driver = write_driver(tmp, name)
    cmd = [*prefix, sys.executable, str(driver), *map(str, args)]
    res = subprocess.run(cmd, env=hub_env(tmp, hub, **env), capture_output=True, text=True, timeout=timeout)
    return CliResult(res.returncode, res.stdout, res.stderr, cmd)


def run_hub_forked(
    tmp: Path, hub: FakeHub | None, name: str, *args: str, timeout: float = 900, **env: str | None
) -> CliResult:
    """Console script ``name``'s ``main()`` in a forked child pointed at ``hub`` (the integration tier):
    a real process (fault hooks, real signals, exit codes) that starts no interpreter."""
    return run_forked(name, *args, env=hub_env(tmp, hub, **env), timeout=timeout, before=route_to_hub)


def machine_markers(*extra: Path) -> list[str]:
    """Fragments that would identify this machine in a pushed file: the working directory, home, the
    temporary folder, ``extra`` paths, and the user name as a path component."""
    import getpass
    import tempfile

    markers = {os.getcwd(), os.path.expanduser("~"), tempfile.gettempdir(), *(str(p) for p in extra)}
    user = getpass.getuser()
    markers |= {f"/{user}/", f"-of-{user}", f"\\{user}\\"}  # the user name inside any path
    return sorted(m for m in markers if len(m) > 1)
