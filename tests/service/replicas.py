"""Several uvicorn replicas on one PostgreSQL database behind HAProxy, as real processes.

Used by ``test_replicas.py`` and ``bench/replicas_bench.py``. HAProxy runs the shipped
``deploy/haproxy.cfg`` itself: :func:`rewrite_config` changes only what has to differ on a
test machine (the ``bind`` address, the ``server`` lines, the docker ``resolvers``, the
process settings of ``global``) and adds a stats socket, through which the harness waits for
health checks and re-addresses a restarted replica (``set server ... addr``), as DNS does in
a deployment. Everything listens on 127.0.0.1 only; :meth:`Cluster.close` kills every
process it started (replicas by pid, HAProxy by its process group), also after a failure.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import httpx

from tests.service.servers import ROOT, CrashServer, free_port, wait_for

HAPROXY_CFG = ROOT / "deploy" / "haproxy.cfg"

#: ``global`` keywords that make sense for a system service but not for a child process.
_GLOBAL_DROPPED = ("daemon", "master-worker", "user", "group", "uid", "gid", "chroot",
                   "pidfile", "stats socket", "log /dev/log", "nbthread")
_SECTIONS = ("global", "defaults", "frontend", "backend", "listen", "resolvers", "peers",
             "userlist", "mailers", "program", "http-errors", "cache", "ring")


def _sections(text: str) -> list[tuple[str, list[str]]]:
    """The configuration as (header line, body lines); the text before any section first."""
    out: list[tuple[str, list[str]]] = [("", [])]
    for line in text.splitlines():
        word = line.split("#", 1)[0].strip().split(" ", 1)[0]
        if line[:1].strip() and word in _SECTIONS:
            out.append((line, []))
        else:
            out[-1][1].append(line)
    return out


def rewrite_config(text: str, bind_port: int, servers: list[tuple[str, int]],
                   stats_socket: Path, served_by_header: bool = False) -> str:
    """``deploy/haproxy.cfg`` for loopback: every ``bind`` on 127.0.0.1:``bind_port``, the
    backend's ``server``/``server-template`` lines replaced by ``servers`` (name, port) with
    the original lines' options (minus the docker resolver), ``resolvers`` sections dropped,
    and a stats socket added. ``served_by_header`` (benchmarks only) names the server that
    answered in an ``X-Served-By`` response header."""
    out: list[str] = []
    for header, body in _sections(text):
        word = header.split()[0] if header.strip() else ""
        if word == "resolvers":
            continue
        if header:
            out.append(header)
        if word == "global":
            body = [line for line in body
                    if not line.strip().startswith(_GLOBAL_DROPPED)]
            body.insert(0, f"    stats socket {stats_socket} mode 600 level admin")
        kept: list[str] = []
        server_options: list[str] | None = None
        for line in body:
            stripped = line.strip()
            if word in ("frontend", "listen") and stripped.startswith("bind "):
                kept.append(f"    bind 127.0.0.1:{bind_port}")
                continue
            if word in ("backend", "listen") and re.match(r"server(-template)?\s", stripped):
                tokens = stripped.split("#", 1)[0].split()
                skip = 4 if tokens[0] == "server-template" else 3  # keyword, name(, n), addr
                server_options = _without_resolver(tokens[skip:])
                continue
            if stripped.startswith(("default-server", "server-template")):
                line = " ".join(["   ", *_without_resolver(stripped.split())])
            kept.append(line)
        if server_options is not None:
            while kept and not kept[-1].strip():
                kept.pop()
            for name, port in servers:
                kept.append(f"    server {name} 127.0.0.1:{port} {' '.join(server_options)}")
            if served_by_header:
                kept.append("    http-response set-header X-Served-By %s")
            kept.append("")
        out.extend(kept)
    return "\n".join(out) + "\n"


def _without_resolver(tokens: list[str]) -> list[str]:
    """Server options without ``resolvers NAME``/``resolve-prefer X``/``init-addr X``."""
    out, skip = [], False
    for token in tokens:
        if skip:
            skip = False
            continue
        if token in ("resolvers", "resolve-prefer", "init-addr", "resolve-opts",
                     "resolve-net"):
            skip = True
            continue
        out.append(token)
    return out


class HAProxy:
    """``haproxy -f CFG -db`` in its own process group, with its stats socket."""

    def __init__(self, workdir: Path, servers: list[tuple[str, int]], backend: str | None = None,
                 served_by_header: bool = False) -> None:
        self.workdir = workdir
        self.port = free_port()
        self.socket_path = workdir / "haproxy.sock"
        self.cfg_path = workdir / "haproxy.cfg"
        self.log_path = workdir / "haproxy.log"
        self.cfg_path.write_text(rewrite_config(HAPROXY_CFG.read_text(), self.port, servers,
                                                self.socket_path, served_by_header))
        self.backend = backend or _backend_name(self.cfg_path.read_text())
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> HAProxy:
        check = subprocess.run(["haproxy", "-c", "-f", str(self.cfg_path)],
                               capture_output=True, text=True, timeout=30, check=False)
        assert check.returncode == 0, (check.stdout + check.stderr, self.cfg_path.read_text())
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen(["haproxy", "-f", str(self.cfg_path), "-db"],
                                         stdout=log, stderr=subprocess.STDOUT,
                                         start_new_session=True)
        wait_for(lambda: True if self.socket_path.exists() else None, 10, what="haproxy")
        return self

    def command(self, line: str) -> str:
        """One command on the stats socket (``show stat``, ``set server ...``)."""
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(5)
            s.connect(str(self.socket_path))
            s.sendall(line.encode() + b"\n")
            chunks = []
            while chunk := s.recv(65536):
                chunks.append(chunk)
        return b"".join(chunks).decode()

    def server_states(self) -> dict[str, str]:
        """{server name: status} of the backend (UP, DOWN, MAINT, "UP 1/2", ...)."""
        lines = self.command("show stat").splitlines()
        head = lines[0].lstrip("# ").split(",")
        states = {}
        for line in lines[1:]:
            row = dict(zip(head, line.split(",")))
            if row.get("pxname") == self.backend and row.get("svname") not in (
                    "FRONTEND", "BACKEND", None):
                states[row["svname"]] = row["status"]
        return states

    def wait_up(self, names: list[str] | None = None, seconds: float = 30.0) -> None:
        def all_up():
            states = self.server_states()
            wanted = names or list(states)
            return True if wanted and all(states.get(n) == "UP" for n in wanted) else None
        wait_for(all_up, seconds, interval=0.1, what=f"haproxy to see {names or 'all'} up")

    def readdress(self, name: str, port: int) -> None:
        """Point server ``name`` at a new loopback port (a restarted replica)."""
        answer = self.command(f"set server {self.backend}/{name} addr 127.0.0.1 port {port}")
        assert "changed" in answer or "no need" in answer, answer

    def stop(self) -> None:
        proc, self.proc = self.proc, None
        if proc is None:
            return
        with _suppress():
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=20)


def _backend_name(cfg: str) -> str:
    found = re.findall(r"^(?:backend|listen)\s+(\S+)", cfg, re.MULTILINE)
    assert found, "no backend in the HAProxy configuration"
    return found[0]


class _suppress:
    def __enter__(self):
        return self

    def __exit__(self, kind, value, tb):
        return kind is not None and issubclass(kind, (ProcessLookupError, PermissionError))


class Cluster:
    """``count`` replicas (``r0``, ``r1``, ...) on ``database_url`` behind HAProxy.

    Each replica has its own ``CROWDPATH_DATA_DIR`` and log under ``workdir``; ``env`` adds
    settings for all of them. ``haproxy=False`` starts the replicas only.
    """

    def __init__(self, database_url: str, count: int, workdir: Path | None = None,
                 env: dict[str, str] | None = None, haproxy: bool = True,
                 served_by_header: bool = False) -> None:
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="crowdpath-replicas-"))
        self.env = {"CROWDPATH_DATABASE_URL": database_url, **(env or {})}
        self.replicas: dict[str, CrashServer] = {}
        for i in range(count):
            data = self.workdir / f"r{i}"
            data.mkdir(parents=True, exist_ok=True)
            self.replicas[f"r{i}"] = CrashServer(data, self.workdir / f"r{i}.log", self.env)
        self.want_haproxy = haproxy
        self.served_by_header = served_by_header
        self.haproxy: HAProxy | None = None

    def start(self) -> Cluster:
        errors: list[BaseException] = []

        def start(server: CrashServer) -> None:
            try:
                server.start()
            except BaseException as exc:  # reported below, after every thread ended
                errors.append(exc)

        threads = [threading.Thread(target=start, args=(s,)) for s in self.replicas.values()]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            raise errors[0]
        if self.want_haproxy:
            self.haproxy = HAProxy(self.workdir, [(n, s.port) for n, s in self.replicas.items()],
                                   served_by_header=self.served_by_header).start()
            self.haproxy.wait_up(list(self.replicas))
        return self

    @property
    def url(self) -> str:
        assert self.haproxy is not None
        return self.haproxy.url

    def kill(self, name: str) -> None:
        self.replicas[name].kill()

    def restart(self, name: str) -> None:
        """Start a killed replica again (on a new port) and tell HAProxy where it is."""
        server = self.replicas[name]
        server.start()
        if self.haproxy is not None:
            self.haproxy.readdress(name, server.port)

    def logs(self) -> str:
        parts = [f"--- {n} ---\n{s.log()[-4000:]}" for n, s in self.replicas.items()]
        if self.haproxy is not None and self.haproxy.log_path.exists():
            parts.append("--- haproxy ---\n"
                         + self.haproxy.log_path.read_text(errors="replace")[-4000:])
        return "\n".join(parts)

    def close(self) -> None:
        if self.haproxy is not None:
            self.haproxy.stop()
        for server in self.replicas.values():
            with _suppress():
                server.kill()


def build_count(base: str, timeout: float = 5.0) -> float:
    """``crowdpath_roadmap_build_seconds_count`` of one replica."""
    from tests.service.conftest import metric

    text = httpx.get(base + "/metrics", timeout=timeout).text
    return metric(text, "crowdpath_roadmap_build_seconds_count")


def now() -> float:
    return time.monotonic()
