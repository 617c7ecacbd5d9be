"""Fixtures shared by every test package: a throwaway PostgreSQL server.

One server per test process (xdist worker), started on first use and destroyed at the end;
each test that wants a database gets a fresh one (``postgres_url``), so tests never see each
other's rows.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import pytest

from tests.postgres_cluster import PostgresCluster


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresCluster]:
    cluster = PostgresCluster().start()
    cluster.wait_ready()
    yield cluster
    cluster.destroy()


@pytest.fixture
def postgres_url(postgres_server: PostgresCluster) -> str:
    """The URL of a new, empty database on the session's server."""
    import psycopg

    name = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(postgres_server.url, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return postgres_server.url.rsplit("/", 1)[0] + f"/{name}"
