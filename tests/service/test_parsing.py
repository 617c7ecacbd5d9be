"""Large bodies parsed in worker processes (service.parsing): the same answers and the same
problems as parsing in the server, from another process, and a parse process that dies is
a 503 that the next body does not inherit."""

from __future__ import annotations

import json
import os
import signal

import orjson
import pytest

from service.parsing import PROCESS_BODY_BYTES, ParsePool
from service.problems import ServiceError
from tests.service.conftest import assert_problem, field_body

LARGE = b" " * (PROCESS_BODY_BYTES + 1)

#: Pairs a batch may hold in the roomy client: its body budget is then over the threshold.
ROOMY_BATCH = 4000


def parsing_pid(body: bytes) -> int:
    return os.getpid()


def refuse(body: bytes, status: int) -> None:
    raise ServiceError(status, "limit_exceeded", "Request exceeds a limit", "too many",
                       "/pairs", limit="pairs", maximum=1, actual=2)


def die(body: bytes) -> None:
    os.kill(os.getpid(), signal.SIGKILL)


@pytest.fixture
def pool():
    p = ParsePool(1)
    yield p
    p.close()


def test_large_bodies_are_parsed_in_another_process_and_small_ones_here(pool):
    assert pool.run(parsing_pid, b"{}") == os.getpid()
    assert pool.run(parsing_pid, LARGE) != os.getpid()
    assert ParsePool(0).run(parsing_pid, LARGE) == os.getpid()


def test_a_parse_processs_error_is_raised_here_as_the_same_problem(pool):
    with pytest.raises(ServiceError) as raised:
        pool.run(refuse, LARGE, 413)
    err = raised.value
    assert (err.status, err.code, err.pointer) == (413, "limit_exceeded", "/pairs")
    assert err.extra == {"limit": "pairs", "maximum": 1, "actual": 2}


def test_a_parse_process_that_dies_is_a_503_and_the_next_body_gets_a_new_one(pool):
    with pytest.raises(ServiceError) as raised:
        pool.run(die, LARGE)
    assert raised.value.status == 503 and "Retry-After" in raised.value.headers
    assert pool.run(parsing_pid, LARGE) != os.getpid()


def big_batch(pairs: int, extra: dict | None = None) -> bytes:
    body = {"pairs": [{"start": [1.0 + i % 7, 1.0], "goal": [9.0, 9.0 - i % 5]}
                      for i in range(pairs)], **(extra or {})}
    text = orjson.dumps(body)
    # Pad with insignificant whitespace past the threshold: the same document, parsed in a
    # parse process.
    return text[:-1] + b" " * (PROCESS_BODY_BYTES + 16) + b"}"


@pytest.fixture
def roomy(make_client):
    """A client whose bodies may pass the parse-process threshold, and a field of it."""
    client = make_client(max_body_bytes=4 << 20, max_batch=ROOMY_BATCH)
    r = client.post("/v1/fields", json=field_body("blob"))
    assert r.status_code == 201, r.text
    return client, r.json()["id"]


@pytest.mark.parametrize("extra", [None, {"planner": "nope"}], ids=["valid", "invalid"])
def test_a_large_body_gets_the_answer_a_small_one_gets(roomy, extra):
    # The law: padding a body past the parse-process threshold changes nothing in its
    # answer (a plan batch, or the same 422).
    client, blob_id = roomy
    small = orjson.dumps({"pairs": [{"start": [1.0 + i % 7, 1.0], "goal": [9.0, 9.0 - i % 5]}
                                    for i in range(6)], **(extra or {})})
    url = f"/v1/fields/{blob_id}/plans"
    headers = {"content-type": "application/json"}
    parsing = client.app.state.runtime.parsing
    a = client.post(url, content=small, headers=headers)
    assert parsing.offloaded == 0
    b = client.post(url, content=big_batch(6, extra), headers=headers)
    assert parsing.offloaded == 1  # parsed in a parse process
    assert a.status_code == b.status_code
    assert a.json() == b.json()
    if extra:
        assert_problem(b, 422)


def test_a_large_batch_over_its_pair_limit_is_the_same_413(roomy):
    client, blob_id = roomy
    r = client.post(f"/v1/fields/{blob_id}/plans", content=big_batch(ROOMY_BATCH + 1),
                    headers={"content-type": "application/json"})
    p = assert_problem(r, 413, "limit_exceeded")
    assert (p["maximum"], p["actual"]) == (ROOMY_BATCH, ROOMY_BATCH + 1)
    assert p["pointer"] == "/pairs"


def test_a_large_upload_is_parsed_in_a_parse_process_and_stored_as_a_small_one(make_client):
    client = make_client(max_body_bytes=4 << 20)
    small = json.dumps(field_body("blob")).encode()
    padded = small[:-1] + b" " * (PROCESS_BODY_BYTES + 16) + b"}"
    headers = {"content-type": "application/json"}
    a = client.post("/v1/fields", content=small, headers=headers)
    b = client.post("/v1/fields", content=padded, headers=headers)
    assert (a.status_code, b.status_code) == (201, 200), (a.text, b.text)
    assert a.json()["id"] == b.json()["id"]
    assert client.app.state.runtime.parsing.offloaded == 1


def test_a_large_estimate_body_is_estimated_as_a_small_one(make_client):
    client = make_client(max_body_bytes=4 << 20)
    tracks = [{"id": str(k), "t": [0.0, 1.0, 2.0], "x": [1.0 + k % 8, 2.0 + k % 7, 3.0],
               "y": [1.0, 2.0, 3.0 + k % 6]} for k in range(40)]
    small = json.dumps({"tracks": tracks, "cell_size": 1.0, "bandwidth": 1.0}).encode()
    padded = small[:-1] + b" " * (PROCESS_BODY_BYTES + 16) + b"}"
    headers = {"content-type": "application/json"}
    a = client.post("/v1/fields:estimate", content=small, headers=headers)
    b = client.post("/v1/fields:estimate", content=padded, headers=headers)
    assert client.app.state.runtime.parsing.offloaded == 1
    assert a.status_code == 201 and b.status_code == 200, (a.text, b.text)
    assert a.json()["id"] == b.json()["id"]


def test_many_concurrent_large_bodies_are_all_parsed(pool):
    # More parses at once than there are processes, and more than any per-process limit
    # would allow (a worker retiring at its limit while parses wait left them waiting for
    # ever on CPython 3.11): every one is answered.
    from concurrent.futures import ThreadPoolExecutor, wait

    threads = ThreadPoolExecutor(8)
    parses = [threads.submit(pool.run, parsing_pid, LARGE) for _ in range(80)]
    done, waiting = wait(parses, timeout=120)
    threads.shutdown(wait=False, cancel_futures=True)
    assert not waiting, f"{len(waiting)} of 80 parses never answered"
    assert os.getpid() not in {p.result() for p in done}
