"""Real uvicorn servers for the crash tests: start on a data dir, SIGKILL, restart.

Modelled on the ``Server`` of ``test_uvicorn.py`` (not imported, so that file stays as it
is), plus :meth:`CrashServer.kill`, per-server environment overrides and a bounded
``wait_for`` helper. Every server listens on 127.0.0.1 only.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import httpx
import orjson

ROOT = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent
STARTUP_SECONDS = 60.0
STOP_SECONDS = 20.0

T = TypeVar("T")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listens_on(pid: int, port: int) -> bool:
    """Whether process ``pid`` or one of its descendants holds the socket listening on
    loopback ``port`` (Linux /proc). A server's /healthz answering is not enough: when two
    tests' servers probe the same free port, the one that loses the bind exits slowly while
    the winner answers for it, and the test then talks to another test's server."""
    try:
        table = Path("/proc/net/tcp").read_text().splitlines()[1:]
    except OSError:  # not Linux: trust /healthz
        return True
    wanted = f"0100007F:{port:04X}"
    inodes = {f"socket:[{row.split()[9]}]" for row in table
              if row.split()[1] == wanted and row.split()[3] == "0A"}  # 0A: LISTEN
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            held = {os.readlink(fd) for fd in (entry / "fd").iterdir()}
        except OSError:  # gone, or not ours to read
            continue
        if held & inodes and _descends_from(int(entry.name), pid):
            return True
    return False


def _descends_from(child: int, ancestor: int) -> bool:
    while child > 1:
        if child == ancestor:
            return True
        try:
            stat = Path(f"/proc/{child}/stat").read_text()
        except OSError:
            return False
        child = int(stat.rsplit(")", 1)[1].split()[1])  # the parent's pid
    return False


class CrashServer:
    """``python -m uvicorn service.main:app`` on a free local port over ``data_dir``."""

    def __init__(self, data_dir: Path, log_path: Path, env: dict[str, str] | None = None,
                 args: tuple[str, ...] = ()) -> None:
        self.data_dir = data_dir
        self.args = tuple(args)  # more uvicorn options, e.g. ("--http", PROTOCOL)
        self.log_path = log_path
        self.extra_env = dict(env or {})
        self.proc: subprocess.Popen | None = None
        self.port = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def start(self) -> CrashServer:
        env = {k: v for k, v in os.environ.items() if not k.startswith("CROWDPATH_")}
        env.update(CROWDPATH_DATA_DIR=str(self.data_dir), PYTHONUNBUFFERED="1")
        env.update(self.extra_env)
        for _ in range(3):  # the free port can be taken between probe and bind
            self.port = free_port()
            with self.log_path.open("ab") as log:
                self.proc = subprocess.Popen(
                    [sys.executable, "-m", "uvicorn", "service.main:app", "--host",
                     "127.0.0.1", "--port", str(self.port), "--log-level", "warning", *self.args],
                    cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
            if self._wait_healthy():
                return self
            self.stop()
        raise AssertionError(f"uvicorn did not come up on 127.0.0.1:\n{self.log()}")

    def _wait_healthy(self) -> bool:
        deadline = time.monotonic() + STARTUP_SECONDS
        while time.monotonic() < deadline:
            if self.proc is None or self.proc.poll() is not None:
                return False
            try:
                if (httpx.get(self.url + "/healthz", timeout=2.0).status_code == 200
                        and listens_on(self.proc.pid, self.port)):
                    return True
            except httpx.HTTPError:
                pass
            time.sleep(0.05)
        return False

    def kill(self) -> int | None:
        """SIGKILL now (no shutdown, no lifespan, no flush) and reap; the exit status."""
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=STOP_SECONDS)
        return proc.returncode

    def stop(self) -> int | None:
        """SIGTERM, then wait (SIGKILL if it will not go); the exit status."""
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=STOP_SECONDS)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=STOP_SECONDS)
        return proc.returncode


def wait_for(probe: Callable[[], T | None], seconds: float, interval: float = 0.05,
             what: str = "condition") -> T:
    """Call ``probe`` until it returns something other than None (bounded in time)."""
    deadline = time.monotonic() + seconds
    while True:
        value = probe()
        if value is not None:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {seconds:g} s waiting for {what}")
        time.sleep(interval)


class PortTaken(Exception):
    """The free port probed for a server was taken by another before it could bind."""


class ServeProcess:
    """``crowdpath serve`` on a free loopback port, as the Dockerfile runs it."""

    def __init__(self, data_dir: Path, log_path: Path, env: dict[str, str] | None = None):
        self.data_dir, self.log_path, self.extra_env = data_dir, log_path, dict(env or {})
        self.proc: subprocess.Popen | None = None
        self.port = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> ServeProcess:
        env = {k: v for k, v in os.environ.items() if not k.startswith("CROWDPATH_")}
        env.update(CROWDPATH_DATA_DIR=str(self.data_dir), PYTHONUNBUFFERED="1",
                   **self.extra_env)
        for _ in range(3):  # the free port can be taken between probe and bind
            self.port = free_port()
            with self.log_path.open("ab") as log:
                self.proc = subprocess.Popen(
                    [str(VENV_BIN / "crowdpath"), "serve", "--host", "127.0.0.1", "--port",
                     str(self.port), "--log-level", "warning"],
                    cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
            try:
                wait_for(self._healthy, 60.0, what=f"crowdpath serve on {self.url}")
                return self
            except PortTaken:
                continue
        raise AssertionError(f"crowdpath serve found no free port:\n{self.log_path.read_text()}")

    def _healthy(self) -> bool | None:
        assert self.proc is not None
        if self.proc.poll() is not None:
            log = self.log_path.read_text(errors="replace")
            if "address already in use" in log.lower():
                self.proc = None
                raise PortTaken(self.port)
            raise AssertionError(log)
        try:
            answered = httpx.get(self.url + "/healthz", timeout=2.0).status_code == 200
        except httpx.HTTPError:
            return None
        if answered and not listens_on(self.proc.pid, self.port):
            # Another test's server holds the port: this one cannot bind; start it again.
            self.stop()
            raise PortTaken(self.port)
        return answered or None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=20)
        self.proc = None

    def connect(self) -> socket.socket:
        return socket.create_connection(("127.0.0.1", self.port), timeout=30)


def read_all(sock: socket.socket) -> bytes:
    """Everything the server sends until it closes the connection (a socket timeout, i.e.
    a connection the server keeps open, raises)."""
    out = b""
    try:
        while chunk := sock.recv(65536):
            out += chunk
    except ConnectionResetError:
        pass
    return out


def status_of(answer: bytes) -> int:
    match = re.match(rb"HTTP/1\.[01] (\d{3}) ", answer)
    assert match, answer[:200]
    return int(match.group(1))


def problem_of(answer: bytes) -> dict:
    head, _, body = answer.partition(b"\r\n\r\n")
    assert b"content-type: application/problem+json" in head.lower(), head
    return orjson.loads(body)
