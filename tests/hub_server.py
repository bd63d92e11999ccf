"""A minimal Hugging Face Hub on 127.0.0.1 for the push tests (the real Hub is not reachable here).

It answers the HTTP routes that `huggingface_hub`'s own client calls when LeRobot and we push and pull: create a
repo, ask for upload modes (every file "regular": sent inline, base64, in the commit; no LFS), commit, create
branches and tags, list refs, repo info, trees and files, validate a card's YAML, and serve files as the Hub's
`resolve` route does (the `X-Repo-Commit`, `ETag` and `Content-Length` headers the client reads, the
`X-Error-Code` of its not-found errors). Repos live in memory, one snapshot per commit.

    with LocalHub() as hub:                    # hub.endpoint = "http://127.0.0.1:<port>"
        env = {**os.environ, **hub.client_env(tmp_path / "hf_home")}
        subprocess.run([...], env=env)          # the real CLIs, pushing and pulling through it
        hub.files("model", "user/repo")         # {path: bytes} at main
"""

from __future__ import annotations

import base64
import hashlib
import json
import re
import threading
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, unquote, urlsplit

REPO_TYPES = {"models": "model", "datasets": "dataset", "spaces": "space"}
API_ROUTE = re.compile(r"^/api/(models|datasets|spaces)/([^/]+/[^/]+)(?:/(revision|preupload|commit|branch|tag|tree|refs)(?:/(.*))?)?$")
RESOLVE_ROUTE = re.compile(r"^/(?:(datasets|spaces)/)?([^/]+/[^/]+)/resolve/([^/]+)/(.+)$")


@dataclass
class Repo:
    """A repo's commits (sha -> {path: bytes}) and refs (branch or tag name -> sha)."""

    commits: dict[str, dict[str, bytes]] = field(default_factory=dict)
    branches: dict[str, str] = field(default_factory=dict)
    tags: dict[str, str] = field(default_factory=dict)

    def resolve(self, revision: str) -> str | None:
        """A branch, a tag or a commit sha -> the commit sha, or None."""
        revision = unquote(revision)
        return self.branches.get(revision) or self.tags.get(revision) or (revision if revision in self.commits else None)

    def commit(self, parent: str, files: dict[str, bytes], message: str) -> str:
        """A new commit of `files` after `parent` -> its sha."""
        listing = json.dumps([parent, message, sorted((p, hashlib.sha256(b).hexdigest()) for p, b in files.items())])
        sha = hashlib.sha1(listing.encode()).hexdigest()
        self.commits[sha] = files
        return sha


class LocalHub:
    """The server, run in a thread for the `with` block; `repos` keyed by (repo type, repo id)."""

    def __init__(self) -> None:
        self.repos: dict[tuple[str, str], Repo] = {}
        self.lock = threading.Lock()
        self.server = ThreadingHTTPServer(("127.0.0.1", 0), _handler_for(self))
        self.endpoint = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self) -> LocalHub:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()

    def client_env(self, hf_home) -> dict[str, str]:
        """What a client process needs to use this Hub: its endpoint, a token, online, a private cache."""
        return {"HF_ENDPOINT": self.endpoint, "HF_TOKEN": "hf_local_test", "HF_HUB_OFFLINE": "0", "HF_HOME": str(hf_home),
                "HF_HUB_DISABLE_TELEMETRY": "1"}

    def files(self, repo_type: str, repo_id: str, revision: str = "main") -> dict[str, bytes]:
        """{path: content} of `repo_id` at `revision`."""
        repo = self.repos[(repo_type, repo_id)]
        return dict(repo.commits[repo.resolve(revision)])


def _handler_for(hub: LocalHub) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, *args) -> None:  # quiet
            pass

        # ------------------------------------------------------------------------------------- replies
        def reply(self, status: int, body: bytes | dict | list = b"", headers: dict | None = None, head: bool = False) -> None:
            data = json.dumps(body).encode() if isinstance(body, (dict, list)) else body
            self.send_response(status)
            self.send_header("Content-Type", "application/json" if isinstance(body, (dict, list)) else "application/octet-stream")
            self.send_header("Content-Length", str(len(data)))
            for key, value in (headers or {}).items():
                self.send_header(key, value)
            self.end_headers()
            if not head:
                self.wfile.write(data)

        def not_found(self, code: str, message: str, head: bool = False) -> None:
            self.reply(404, {"error": message}, {"X-Error-Code": code, "X-Error-Message": message}, head=head)

        def body(self) -> bytes:
            return self.rfile.read(int(self.headers.get("Content-Length", 0)))

        def repo(self, kind: str, repo_id: str) -> Repo | None:
            return hub.repos.get((kind, repo_id))

        # ------------------------------------------------------------------------------------- routes
        def do_HEAD(self) -> None:
            self.route("HEAD")

        def do_GET(self) -> None:
            self.route("GET")

        def do_POST(self) -> None:
            self.route("POST")

        def do_DELETE(self) -> None:
            self.route("DELETE")

        def route(self, method: str) -> None:
            url = urlsplit(self.path)
            with hub.lock:
                if method == "POST" and url.path == "/api/repos/create":
                    return self.create_repo(json.loads(self.body()))
                if method == "POST" and url.path == "/api/validate-yaml":
                    self.body()
                    return self.reply(200, {})
                if match := API_ROUTE.match(url.path):
                    kind, repo_id, action, rest = REPO_TYPES[match[1]], match[2], match[3], match[4] or ""
                    return self.api(method, kind, repo_id, action, rest, parse_qs(url.query))
                if (match := RESOLVE_ROUTE.match(url.path)) and method in ("HEAD", "GET"):
                    return self.resolve(REPO_TYPES[match[1] or "models"], match[2], match[3], unquote(match[4]),
                                        head=method == "HEAD")
            self.reply(400, {"error": f"LocalHub: no route for {method} {url.path}"})

        def create_repo(self, request: dict) -> None:
            kind = request.get("type") or "model"
            repo_id = f"{request['organization']}/{request['name']}" if request.get("organization") else request["name"]
            prefix = "" if kind == "model" else f"{kind}s/"
            url = {"url": f"{hub.endpoint}/{prefix}{repo_id}", "name": repo_id}
            if (kind, repo_id) in hub.repos:
                return self.reply(409, {"error": "You already created this repo", **url})
            repo = hub.repos[(kind, repo_id)] = Repo()
            repo.branches["main"] = repo.commit("", {".gitattributes": b"*.safetensors filter=lfs diff=lfs merge=lfs -text\n"},
                                                "initial commit")
            self.reply(200, url)

        def api(self, method: str, kind: str, repo_id: str, action: str | None, rest: str, query: dict) -> None:
            repo = self.repo(kind, repo_id)
            if repo is None:
                return self.not_found("RepoNotFound", f"Repository {repo_id} not found", head=method == "HEAD")
            if action in (None, "revision") and method == "GET":
                return self.info(kind, repo_id, repo, rest or "main")
            if action == "refs" and method == "GET":
                def refs(names, kind_):
                    return [{"name": n, "ref": f"refs/{kind_}/{n}", "targetCommit": s} for n, s in names.items()]
                return self.reply(200, {"branches": refs(repo.branches, "heads"), "tags": refs(repo.tags, "tags"), "converts": []})
            if action == "tree" and method == "GET":
                revision, _, folder = rest.partition("/")
                return self.tree(repo, revision, unquote(folder))
            if action == "preupload" and method == "POST":
                files = json.loads(self.body())["files"]
                return self.reply(200, {"files": [{"path": f["path"], "uploadMode": "regular", "shouldIgnore": False} for f in files]})
            if action == "commit" and method == "POST":
                return self.commit(kind, repo_id, repo, rest)
            if action == "branch" and method == "POST":
                request = json.loads(self.body() or b"{}")
                if rest in repo.branches:
                    return self.reply(409, {"error": f"Branch {rest} already exists"})
                repo.branches[unquote(rest)] = repo.resolve(request.get("startingPoint") or "main")
                return self.reply(200, {})
            if action == "tag" and method == "POST":
                request = json.loads(self.body())
                if request["tag"] in repo.tags:
                    return self.reply(409, {"error": f"Tag {request['tag']} already exists"})
                sha = repo.resolve(rest)
                if sha is None:
                    return self.not_found("RevisionNotFound", f"Invalid rev id: {rest}")
                repo.tags[request["tag"]] = sha
                return self.reply(200, {})
            if action == "tag" and method == "DELETE":
                if repo.tags.pop(unquote(rest), None) is None:
                    return self.not_found("RevisionNotFound", f"Invalid rev id: {rest}")
                return self.reply(200, {})
            self.reply(400, {"error": f"LocalHub: no route for {method} {action}"})

        def info(self, kind: str, repo_id: str, repo: Repo, revision: str) -> None:
            sha = repo.resolve(revision)
            if sha is None:
                return self.not_found("RevisionNotFound", f"Invalid rev id: {revision}")
            files = repo.commits[sha]
            self.reply(200, {"id": repo_id, "_id": repo_id, "sha": sha, "private": False, "disabled": False, "gated": False,
                             "downloads": 0, "likes": 0, "tags": [], "lastModified": "2026-12-14T00:00:00.000Z",
                             "siblings": [{"rfilename": path, "size": len(data)} for path, data in sorted(files.items())]})

        def tree(self, repo: Repo, revision: str, folder: str) -> None:
            sha = repo.resolve(revision)
            if sha is None:
                return self.not_found("RevisionNotFound", f"Invalid rev id: {revision}")
            prefix = f"{folder.rstrip('/')}/" if folder else ""
            entries, folders = [], set()
            for path, data in sorted(repo.commits[sha].items()):
                if not path.startswith(prefix):
                    continue
                parts = path[len(prefix):].split("/")
                for depth in range(1, len(parts)):
                    folders.add(prefix + "/".join(parts[:depth]))
                entries.append({"type": "file", "path": path, "size": len(data), "oid": hashlib.sha1(data).hexdigest()})
            if prefix and not entries:
                return self.not_found("EntryNotFound", f"{folder} does not exist at {revision}")
            entries += [{"type": "directory", "path": f, "oid": hashlib.sha1(f.encode()).hexdigest(), "size": 0} for f in sorted(folders)]
            self.reply(200, entries)

        def commit(self, kind: str, repo_id: str, repo: Repo, revision: str) -> None:
            branch = unquote(revision)
            parent = repo.branches.get(branch)
            if parent is None:
                return self.not_found("RevisionNotFound", f"Invalid rev id: {revision}")
            files, message = dict(repo.commits[parent]), ""
            for line in self.body().splitlines():
                item = json.loads(line)
                value = item["value"]
                if item["key"] == "header":
                    message = value.get("summary", "")
                elif item["key"] == "file":
                    files[value["path"]] = base64.b64decode(value["content"]) if value.get("encoding") == "base64" else value["content"].encode()
                elif item["key"] == "deletedFile":
                    files.pop(value["path"], None)
                elif item["key"] == "deletedFolder":
                    files = {p: b for p, b in files.items() if not p.startswith(value["path"].rstrip("/") + "/")}
                else:
                    return self.reply(400, {"error": f"LocalHub: commit operation {item['key']!r} is not supported (no LFS here)"})
            sha = repo.branches[branch] = repo.commit(parent, files, message)
            prefix = "" if kind == "model" else f"{kind}s/"
            self.reply(200, {"commitUrl": f"{hub.endpoint}/{prefix}{repo_id}/commit/{sha}", "commitOid": sha})

        def resolve(self, kind: str, repo_id: str, revision: str, path: str, head: bool) -> None:
            repo = self.repo(kind, repo_id)
            if repo is None:
                return self.not_found("RepoNotFound", f"Repository {repo_id} not found", head=head)
            sha = repo.resolve(revision)
            if sha is None:
                return self.not_found("RevisionNotFound", f"Invalid rev id: {revision}", head=head)
            data = repo.commits[sha].get(path)
            if data is None:
                return self.not_found("EntryNotFound", f"{path} does not exist at {revision}", head=head)
            self.reply(200, data, {"X-Repo-Commit": sha, "ETag": f'"{hashlib.sha256(data).hexdigest()}"'}, head=head)

    return Handler
