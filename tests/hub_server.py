"""A loopback fake of the parts of the Hugging Face hub's HTTP API that downloads use.

It lets the real ``huggingface_hub`` client run against ``HF_ENDPOINT=http://127.0.0.1:PORT``:

- ``GET /api/models/{repo}[/revision/{rev}]``: model info (``sha``, ``siblings``);
- ``GET /api/models/{repo}/tree/{rev}``: the file list ``snapshot_download`` walks;
- ``HEAD|GET /{repo}/resolve/{rev}/{filename}``: ``X-Repo-Commit`` and ``ETag`` (the git blob sha1) for
  regular files; for LFS-like files (weights) a 302 to ``/lfs/{sha256}`` with ``X-Linked-Etag`` (the sha256)
  and ``X-Linked-Size``, as the hub answers with its CDN;
- ``Range: bytes=N-`` / ``bytes=N-M`` (206), and hub-style 404s (``X-Error-Code`` RepoNotFound,
  RevisionNotFound, EntryNotFound).

Repos are in-memory: ``{repo_id: {"refs": {branch or tag: commit}, "commits": {commit: {filename: bytes}}}}``.
Every request is recorded (method, path, repo file it served, Range header) so tests can assert what
was, and was not, fetched. :meth:`FakeHub.cut` breaks a download mid-body to simulate a network failure.
"""

from __future__ import annotations

import hashlib
import json
import socket
import threading
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import unquote, urlsplit

LFS_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth", ".ckpt", ".pkl", ".zip")


@dataclass(frozen=True)
class Recorded:
    method: str
    path: str
    filename: str | None
    range: str | None


@dataclass
class _Cut:
    times: int
    fraction: float
    then_status: int | None
    broken: bool = False


def git_blob_sha1(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


class FakeHub:
    """Threaded HTTP server on 127.0.0.1 (random port) serving in-memory repos."""

    def __init__(self) -> None:
        self.repos: dict[str, dict[str, dict]] = {}
        self.requests: list[Recorded] = []
        self._cuts: dict[str, _Cut] = {}
        self._lfs: dict[str, tuple[str, bytes]] = {}
        self._connections: set[socket.socket] = set()
        #: commit -> the sha the model-info API claims for it (a hostile hub can lie)
        self.reported_sha: dict[str, str] = {}
        #: file name -> the size the model-info API claims for it (None: no size at all)
        self.reported_size: dict[str, int | None] = {}
        self._lock = threading.Lock()
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    # --- repos ---

    def add_commit(self, repo_id: str, files: dict[str, bytes], *, branch: str = "main",
                   tags: tuple[str, ...] = ()) -> str:
        """Add a commit holding exactly ``files`` on ``branch`` (created or moved) and return its sha."""
        repo = self.repos.setdefault(repo_id, {"refs": {}, "commits": {}})
        digest = hashlib.sha1(f"{repo_id}:{len(repo['commits'])}".encode())
        for name in sorted(files):
            digest.update(name.encode() + hashlib.sha256(files[name]).digest())
        commit = digest.hexdigest()
        repo["commits"][commit] = dict(files)
        for ref in (branch, *tags):
            repo["refs"][ref] = commit
        with self._lock:
            for name, data in files.items():
                if name.endswith(LFS_SUFFIXES):
                    self._lfs[hashlib.sha256(data).hexdigest()] = (name, data)
        return commit

    def cut(self, filename: str, *, times: int = 1, fraction: float = 0.5, then_status: int | None = None) -> None:
        """Break the next ``times`` downloads of ``filename`` after ``fraction`` of its bytes (connection closed).

        With ``then_status``, every later request for its content gets that HTTP status (the hub went down)
        until :meth:`heal`; without it, later requests are served normally (a resumed download succeeds).
        """
        with self._lock:
            self._cuts[filename] = _Cut(times, fraction, then_status)

    def heal(self) -> None:
        with self._lock:
            self._cuts.clear()

    def fetched(self, filename: str) -> list[Recorded]:
        """Requests that transferred (or tried to transfer) the content of ``filename``."""
        return [r for r in self.requests if r.filename == filename and r.method == "GET"]

    # --- server ---

    @property
    def url(self) -> str:
        assert self._server is not None, "start() the server first"
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}"

    def start(self) -> FakeHub:
        hub = self

        class Handler(_Handler):
            fake = hub

        self._server = _Server(("127.0.0.1", 0), Handler)
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05},
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop listening and drop kept-alive connections: the hub is unreachable from now on."""
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        with self._lock:
            connections, self._connections = list(self._connections), set()
        for connection in connections:
            try:
                connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def __enter__(self) -> FakeHub:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- lookups used by the handler ---

    def _resolve(self, repo_id: str, revision: str) -> str | None:
        repo = self.repos[repo_id]
        if revision in repo["refs"]:
            return repo["refs"][revision]
        return revision if revision in repo["commits"] else None

    def _record(self, method: str, path: str, filename: str | None, range_header: str | None) -> None:
        with self._lock:
            self.requests.append(Recorded(method, path, filename, range_header))

    def _take_cut(self, filename: str) -> tuple[str, _Cut | None]:
        """("cut", cut) to break this transfer, ("down", cut) to refuse it, ("ok", None) to serve it."""
        with self._lock:
            cut = self._cuts.get(filename)
            if cut is None:
                return "ok", None
            if cut.times > 0:
                cut.times -= 1
                cut.broken = True
                return "cut", cut
            if cut.broken and cut.then_status is not None:
                return "down", cut
            return "ok", None


class _Server(ThreadingHTTPServer):
    daemon_threads = True

    def handle_error(self, request, client_address) -> None:
        # Cut connections raise in the handler thread by design; keep the test output clean.
        pass


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    fake: FakeHub

    def setup(self) -> None:
        super().setup()
        with self.fake._lock:
            self.fake._connections.add(self.connection)

    def finish(self) -> None:
        with self.fake._lock:
            self.fake._connections.discard(self.connection)
        super().finish()

    def log_message(self, format: str, *args: object) -> None:
        pass

    def do_HEAD(self) -> None:
        self._dispatch(head=True)

    def do_GET(self) -> None:
        self._dispatch(head=False)

    # --- routing ---

    def _dispatch(self, head: bool) -> None:
        raw_path = urlsplit(self.path).path
        parts = raw_path.split("/")
        method = "HEAD" if head else "GET"
        if raw_path.startswith("/api/models/") and len(parts) >= 5:
            self.fake._record(method, raw_path, None, None)
            self._api(parts[3:])
        elif raw_path.startswith("/lfs/") and len(parts) == 3:
            entry = self.fake._lfs.get(parts[2])
            self.fake._record(method, raw_path, entry[0] if entry else None, self.headers.get("Range"))
            if entry is None:
                self._error(404, "EntryNotFound")
            else:
                self._content(entry[0], entry[1], head, {"ETag": f'"{parts[2]}"'})
        elif len(parts) >= 6 and parts[3] == "resolve":
            filename = unquote("/".join(parts[5:]))
            self.fake._record(method, raw_path, filename, self.headers.get("Range"))
            self._resolve_file(f"{parts[1]}/{parts[2]}", unquote(parts[4]), filename, head)
        else:
            self.fake._record(method, raw_path, None, None)
            self._error(404, None)

    def _api(self, parts: list[str]) -> None:
        repo_id = f"{parts[0]}/{parts[1]}"
        if repo_id not in self.fake.repos:
            return self._error(404, "RepoNotFound")
        rest = parts[2:]
        if not rest:
            kind, revision, sub = "revision", "main", []
        elif len(rest) >= 2 and rest[0] in ("revision", "tree"):
            kind, revision, sub = rest[0], unquote(rest[1]), rest[2:]
        else:
            return self._error(404, None)
        commit = self.fake._resolve(repo_id, revision)
        if commit is None:
            return self._error(404, "RevisionNotFound")
        files = self.fake.repos[repo_id]["commits"][commit]
        if kind == "revision":
            body = {"id": repo_id, "sha": self.fake.reported_sha.get(commit, commit), "private": False,
                    "siblings": [{"rfilename": n, "size": self.fake.reported_size.get(n, len(data))}
                                 for n, data in files.items()]}
        elif sub:
            return self._json([])  # repos here are flat: no sub-folders to list
        else:
            body = [self._tree_entry(name, data) for name, data in sorted(files.items())]
        self._json(body)

    @staticmethod
    def _tree_entry(name: str, data: bytes) -> dict:
        entry = {"type": "file", "oid": git_blob_sha1(data), "size": len(data), "path": name}
        if name.endswith(LFS_SUFFIXES):
            entry["lfs"] = {"oid": hashlib.sha256(data).hexdigest(), "size": len(data), "pointerSize": 134}
        return entry

    def _resolve_file(self, repo_id: str, revision: str, filename: str, head: bool) -> None:
        if repo_id not in self.fake.repos:
            return self._error(404, "RepoNotFound")
        commit = self.fake._resolve(repo_id, revision)
        if commit is None:
            return self._error(404, "RevisionNotFound")
        files = self.fake.repos[repo_id]["commits"][commit]
        if filename not in files:
            return self._error(404, "EntryNotFound", {"X-Repo-Commit": commit})
        data = files[filename]
        if filename.endswith(LFS_SUFFIXES):
            sha256 = hashlib.sha256(data).hexdigest()
            # The hub's answer for LFS files: a redirect to its CDN carrying the file's metadata.
            self._send(302, b"", {"Location": f"/lfs/{sha256}", "X-Repo-Commit": commit, "X-Linked-Etag": f'"{sha256}"',
                                  "X-Linked-Size": str(len(data)), "ETag": f'"{git_blob_sha1(data)}"'}, head)
        else:
            self._content(filename, data, head, {"X-Repo-Commit": commit, "ETag": f'"{git_blob_sha1(data)}"'})

    # --- responses ---

    def _content(self, filename: str, data: bytes, head: bool, headers: dict[str, str]) -> None:
        status, start, end = 200, 0, len(data)
        range_header = self.headers.get("Range")
        if range_header and range_header.startswith("bytes="):
            first, _, last = range_header[len("bytes="):].partition("-")
            start, end = int(first), (int(last) + 1 if last else len(data))
            status = 206
            headers = {**headers, "Content-Range": f"bytes {start}-{end - 1}/{len(data)}"}
        body = data[start:end]
        if head:
            return self._send(status, body, headers, head=True)
        action, cut = self.fake._take_cut(filename)
        if action == "down":
            return self._error(cut.then_status, None)
        if action == "cut":
            self.send_response(status)
            for key, value in {**headers, "Content-Length": str(len(body))}.items():
                self.send_header(key, value)
            self.end_headers()
            self.wfile.write(body[: int(len(body) * cut.fraction)])
            self.wfile.flush()
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)
            return None
        self._send(status, body, headers, head=False)

    def _json(self, body: object) -> None:
        self._send(200, json.dumps(body).encode(), {"Content-Type": "application/json"}, head=False)

    def _error(self, status: int, code: str | None, headers: dict[str, str] | None = None) -> None:
        extra = {**(headers or {}), **({"X-Error-Code": code} if code else {})}
        self._send(status, json.dumps({"error": code or "error"}).encode(),
                   {"Content-Type": "application/json", **extra}, head=self.command == "HEAD")

    def _send(self, status: int, body: bytes, headers: dict[str, str], head: bool) -> None:
        self.send_response(status)
        for key, value in {**headers, "Content-Length": str(len(body))}.items():
            self.send_header(key, value)
        self.end_headers()
        if not head:
            self.wfile.write(body)
