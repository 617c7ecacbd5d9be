"""A throwaway PostgreSQL cluster for tests: initdb in a temporary folder, a free local port.

The server binaries come from Debian's ``postgresql`` package (``/usr/lib/postgresql/N/bin``;
``.ci/run`` installs it where missing). PostgreSQL refuses to run as root, so when the tests
run as root the cluster runs as the ``postgres`` system user the package creates. It listens
on 127.0.0.1 only, trusts local connections, and is stopped (and its folder removed) by
:meth:`PostgresCluster.stop`. A missing server is an error, never a skip: the store's
contract must be checked against both backends.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from tests.service.servers import free_port

USER = "crowdpath"
DATABASE = "crowdpath"


def server_binaries() -> Path:
    """The newest installed PostgreSQL server binaries, or a clear error."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"),
                   key=lambda p: int(Path(p).parts[4]))
    if not found:
        raise RuntimeError("PostgreSQL server binaries are missing: apt-get install postgresql "
                           "(.ci/run does this on a fresh machine)")
    return Path(found[-1]).parent


class PostgresCluster:
    """One PostgreSQL server on a free port of 127.0.0.1 over a fresh data folder."""

    def __init__(self) -> None:
        self.bin = server_binaries()
        self.root = Path(tempfile.mkdtemp(prefix="crowdpath-pg-"))
        self.data = self.root / "data"
        self.port = free_port()
        self._run_as = "postgres" if os.geteuid() == 0 else None
        if self._run_as:
            entry = pwd.getpwnam(self._run_as)
            os.chown(self.root, entry.pw_uid, entry.pw_gid)

    @property
    def url(self) -> str:
        return f"postgresql://{USER}@127.0.0.1:{self.port}/{DATABASE}"

    def _command(self, *args: str) -> list[str]:
        if self._run_as:
            return ["runuser", "-u", self._run_as, "--", *args]
        return list(args)

    def _run(self, *args: str) -> None:
        subprocess.run(self._command(*args), check=True, capture_output=True, timeout=120)

    def start(self) -> "PostgresCluster":
        """initdb (first time) and start the server; returns once it accepts connections."""
        if not self.data.exists():
            self._run(str(self.bin / "initdb"), "-D", str(self.data), "-U", USER,
                      "--auth=trust", "-E", "UTF8", "--no-sync")
            self._create_database = True
        options = (f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 "
                   "-c fsync=off -c full_page_writes=off -c max_connections=200")
        self._run(str(self.bin / "pg_ctl"), "-D", str(self.data), "-l",
                  str(self.root / "server.log"), "-o", options, "-w", "-t", "60", "start")
        if getattr(self, "_create_database", False):
            self._run(str(self.bin / "createdb"), "-h", "127.0.0.1", "-p", str(self.port),
                      "-U", USER, DATABASE)
            self._create_database = False
        return self

    def stop(self, mode: str = "fast") -> None:
        """Stop the server (``immediate`` is as abrupt as a crash); the data stays."""
        subprocess.run(self._command(str(self.bin / "pg_ctl"), "-D", str(self.data), "-m",
                                     mode, "-w", "stop"), capture_output=True, timeout=60)

    def destroy(self) -> None:
        """Stop the server and remove its folder."""
        self.stop("immediate")
        shutil.rmtree(self.root, ignore_errors=True)

    def wait_ready(self, timeout: float = 30.0) -> None:
        import psycopg

        deadline = time.monotonic() + timeout
        while True:
            try:
                with psycopg.connect(self.url, connect_timeout=2):
                    return
            except psycopg.OperationalError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
