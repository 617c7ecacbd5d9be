"""Hostile bodies: each gets a clear 4xx problem (never a crash or a 5xx), in bounded memory.

Deeply nested JSON, numbers no float or 64-bit integer holds, giant strings, wrong or lying
content types, truncated JSON and .npz archives, zip bombs (declared and real), pickles
inside .npz, a polygon with a million vertices, batches and matrices over their limits.

Every answer is checked for its status, the ``application/problem+json`` media type and a
``detail`` that says what to fix (the words a client needs to act on it). The app runs in
open mode (no API keys) with small limits; the body limit is 6 MiB so that a 5 MB string is
near it.
"""

from __future__ import annotations

import contextlib
import io
import json
import threading
import time
import zipfile
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from tests.service.conftest import (
    BOUNDS,
    assert_problem,
    field_body,
    field_npz,
    grids,
    npz_bytes,
    plan_body,
    upload,
)

MIB = 1 << 20

#: Small limits; a 6 MiB body limit puts a 5 MB string near it.
HOSTILE_LIMITS: dict[str, Any] = {
    "max_body_bytes": 6 * MIB,
    "max_grid_cells": 2500,
    "max_obstacle_vertices": 500,
    "max_samples": 2000,
    "default_samples": 300,
    "max_batch": 8,
    "max_matrix_cells": 32,
    "max_points": 64,
    "max_tracks": 50,
}

#: What parse_npz_field accepts as the archive's declared uncompressed size at these limits.
NPZ_DECLARED_LIMIT = (8 * 5 * HOSTILE_LIMITS["max_grid_cells"] + MIB
                      + 4 * (48 * HOSTILE_LIMITS["max_obstacle_vertices"] + 4096))

#: Growth of the process's peak memory a hostile request may cause (the server runs in the
#: test process).
MEMORY_BUDGET = 200 * MIB

JSON = {"content-type": "application/json"}
NPZ = {"content-type": "application/x-npz"}
TRACKS = [{"id": 1, "t": [0, 0.4, 0.8], "x": [1, 1.5, 2], "y": [2, 2, 2]},
          {"id": 2, "t": [0, 0.4, 0.8], "x": [3, 3.5, 4], "y": [2, 2.5, 3]}]


@pytest.fixture
def hostile(make_client):
    return make_client(**HOSTILE_LIMITS)


@pytest.fixture
def field_id(hostile) -> str:
    return upload(hostile, field_body("blob"))


def assert_clear(response, status: int, code: str | None = None, *mentions: str,
                 pointer: Any = ...) -> dict[str, Any]:
    """A problem+json answer with this status whose detail names every one of ``mentions``
    (case-insensitive), and which does not echo a hostile body back."""
    body = assert_problem(response, status, code, pointer)
    detail = body["detail"].lower()
    for word in mentions:
        assert word.lower() in detail, f"detail does not say {word!r}: {body['detail']!r}"
    assert len(response.content) < 20_000, "the answer echoes the request back"
    return body


def assert_limit(response, limit: str, maximum: int, actual: int | None = None,
                 pointer: Any = ...) -> dict[str, Any]:
    """A 413 naming the limit, its value and (if known) what was asked, with the advice."""
    body = assert_clear(response, 413, "limit_exceeded", limit, str(maximum), "split the request",
                        pointer=pointer)
    assert body["limit"] == limit and body["maximum"] == maximum, body
    if actual is not None:
        assert body["actual"] == actual and str(actual) in body["detail"], body
    return body


# -- memory ------------------------------------------------------------------------------------
def _status_bytes(key: str) -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    raise LookupError(key)


@contextlib.contextmanager
def peak_rss_growth() -> Iterator[list[int]]:
    """Yields a list that ends up holding the growth of peak RSS (bytes) during the block:
    VmHWM after resetting it through /proc/self/clear_refs, else VmRSS sampled every 2 ms."""
    out: list[int] = []
    base = _status_bytes("VmRSS")
    try:
        with open("/proc/self/clear_refs", "w") as refs:
            refs.write("5")  # reset the peak (VmHWM) to the current RSS
        sampler = None
    except OSError:
        samples = [base]
        stop = threading.Event()

        def sample() -> None:
            while not stop.is_set():
                samples.append(_status_bytes("VmRSS"))
                time.sleep(0.002)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
    try:
        yield out
    finally:
        if sampler is None:
            out.append(_status_bytes("VmHWM") - base)
        else:
            stop.set()
            sampler.join()
            out.append(max(samples) - base)


# -- .npz construction -----------------------------------------------------------------------
def npy_header(shape: tuple[int, ...], descr: str = "<f8") -> bytes:
    f = io.BytesIO()
    np.lib.format.write_array_header_1_0(f, {"descr": descr, "fortran_order": False,
                                             "shape": shape})
    return f.getvalue()


def small_members() -> dict[str, bytes]:
    """The .npy members of a valid tiny field upload."""
    out = {}
    for name, array in {"bounds": np.asarray(BOUNDS), **grids()}.items():
        f = io.BytesIO()
        np.save(f, array)
        out[name + ".npy"] = f.getvalue()
    return out


def zeros_bomb(zero_bytes: int, shape: tuple[int, int]) -> bytes:
    """A .npz whose density.npy really inflates to a header plus ``zero_bytes`` zeros; the
    archive is a few hundred KB. Built by streaming, never holding the zeros."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in small_members().items():
            if name != "density.npy":
                archive.writestr(name, data)
        with archive.open("density.npy", "w") as member:
            member.write(npy_header(shape))
            chunk = bytes(MIB)
            for _ in range(zero_bytes // MIB):
                member.write(chunk)
    return buffer.getvalue()


def patch_declared_size(data: bytes, member: str, size: int) -> bytes:
    """Rewrite the uncompressed size that ``member``'s central directory entry (and local
    header) declare; the compressed data is unchanged."""
    out = bytearray(data)
    target = member.encode()
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        info = archive.getinfo(member)
    local = info.header_offset
    assert out[local:local + 4] == b"PK\x03\x04"
    out[local + 22:local + 26] = size.to_bytes(4, "little")
    position = 0
    while (position := out.find(b"PK\x01\x02", position)) >= 0:
        name_length = int.from_bytes(out[position + 28:position + 30], "little")
        if bytes(out[position + 46:position + 46 + name_length]) == target:
            out[position + 24:position + 28] = size.to_bytes(4, "little")
            return bytes(out)
        position += 4
    raise AssertionError(f"{member} not in the central directory")


@pytest.fixture(scope="module")
def bomb() -> bytes:
    """300 MB of zeros in density.npy (shape 6000 x 6250 float64), about 300 KB compressed."""
    data = zeros_bomb(300 * MIB, (6000, 6250))
    assert len(data) < HOSTILE_LIMITS["max_body_bytes"] // 4
    return data


# -- deeply nested JSON -----------------------------------------------------------------------
NESTED = b"[" * 100_000 + b"]" * 100_000
NESTED_MEMBER = b'{"start": ' + NESTED + b', "goal": [9, 9]}'

#: FastAPI parses the bodies of the planning routes itself: a RecursionError or ValueError
#: (not a JSONDecodeError) there becomes its generic HTTPException(400, "There was an error
#: parsing the body"), answered as code http_error, title "Error", a detail that does not say
#: what is wrong (service/problems.py _http handler).
FASTAPI_BODY_ERROR = ("bug: FastAPI's generic 400 'There was an error parsing the body' "
                      "(code http_error) for bodies json.loads raises other than "
                      "JSONDecodeError on (nesting, 10**10000, non-UTF-8); it should be "
                      "malformed_json saying what is wrong")


@pytest.mark.parametrize("path, body", [
    pytest.param("/v1/fields", NESTED, id="upload"),
    pytest.param("/v1/fields:estimate", NESTED, id="estimate"),
    pytest.param("/v1/fields:estimate", b'{"tracks": ' + NESTED + b'}', id="estimate-member"),
])
def test_deeply_nested_json_is_malformed(hostile, path, body):
    r = hostile.post(path, content=body, headers=JSON)
    assert_clear(r, 400, "malformed_json", "not valid json", "depth")


@pytest.mark.parametrize("route", ["plan", "plans", "matrix", "tree", "invasiveness", "roadmaps"])
@pytest.mark.parametrize("body", [NESTED, NESTED_MEMBER], ids=["array", "member"])
def test_deeply_nested_json_to_planning_routes_is_malformed(hostile, field_id, route, body):
    r = hostile.post(f"/v1/fields/{field_id}/{route}", content=body, headers=JSON)
    assert_clear(r, 400, "malformed_json", "not valid json")


def test_deeply_nested_json_to_planning_routes_is_a_400_problem(hostile, field_id):
    """What holds today despite the vague detail: a 400 problem, not a crash."""
    for body in (NESTED, NESTED_MEMBER):
        r = hostile.post(f"/v1/fields/{field_id}/plan", content=body, headers=JSON)
        assert_problem(r, 400)


def test_nested_but_shallow_json_is_fine(hostile, field_id):
    """Sanity: nesting within the parser's depth still gets a plain validation error."""
    body = b'{"start": ' + b"[" * 500 + b"]" * 500 + b', "goal": [9, 9]}'
    r = hostile.post(f"/v1/fields/{field_id}/plan", content=body, headers=JSON)
    assert_clear(r, 422, "validation_error", "/start", pointer=...)


# -- numbers no float or 64-bit integer holds ---------------------------------------------------
HUGE_INT = "1" + "0" * 10_000


def replace_bounds(text: str) -> bytes:
    body = json.dumps(field_body("blob"))
    assert "[0.0, 0.0, 10.0, 10.0]" in body
    return body.replace("[0.0, 0.0, 10.0, 10.0]", f"[0.0, 0.0, {text}, 10.0]").encode()


def test_float_overflow_in_upload_points_at_it(hostile):
    r = hostile.post("/v1/fields", content=replace_bounds("1e400"), headers=JSON)
    assert_clear(r, 422, "validation_error", "/bounds/2", "finite", pointer="/bounds/2")


def test_float_overflow_in_plan_points_at_it(hostile, field_id):
    r = hostile.post(f"/v1/fields/{field_id}/plan",
                     content=b'{"start": [1e400, 1], "goal": [9, 9]}', headers=JSON)
    assert_clear(r, 422, "validation_error", "/start/0", "finite", pointer="/start/0")


def test_float_overflow_in_estimate_points_at_it(hostile):
    body = json.dumps({"tracks": TRACKS}).replace("[1, 1.5, 2]", "[1, 1e400, 2]").encode()
    r = hostile.post("/v1/fields:estimate", content=body, headers=JSON)
    assert_clear(r, 422, "validation_error", "/tracks/0/x/1", "finite",
                 pointer="/tracks/0/x/1")


def test_ten_thousand_digit_integer_in_upload_is_refused(hostile):
    r = hostile.post("/v1/fields", content=replace_bounds(HUGE_INT), headers=JSON)
    assert_clear(r, 400, "malformed_json", "not valid json", "column")


def test_ten_thousand_digit_integer_in_plan_is_refused(hostile, field_id):
    body = ('{"start": [' + HUGE_INT + ', 1], "goal": [9, 9]}').encode()
    r = hostile.post(f"/v1/fields/{field_id}/plan", content=body, headers=JSON)
    assert r.status_code in (400, 422), r.text
    assert_clear(r, r.status_code, None, "/start" if r.status_code == 422 else "json")


#: limit_exceeded puts the asked-for number in the problem (``actual``) and
#: problem_response serialises with orjson, which refuses integers beyond 64 bits:
#: "TypeError: Integer exceeds 64-bit range" while answering, so a 500.
BIG_INT_LIMIT = ("bug: a limit_exceeded problem for an integer >= 2**64 (roadmap samples) "
                 "fails to serialise (orjson: Integer exceeds 64-bit range) -> 500; "
                 "service/problems.py limit_exceeded/problem_response")


@pytest.mark.parametrize("samples", [2**64, 10**30], ids=["2**64", "10**30"])
def test_samples_beyond_64_bits_is_413_naming_the_limit(hostile, field_id, samples):
    r = hostile.post(f"/v1/fields/{field_id}/plan", json=plan_body(samples=samples))
    assert_limit(r, "roadmap samples", 2000, pointer="/roadmap/samples")


def test_samples_within_64_bits_is_413_naming_the_limit(hostile, field_id):
    r = hostile.post(f"/v1/fields/{field_id}/plan", json=plan_body(samples=2**63 - 1))
    assert_limit(r, "roadmap samples", 2000, 2**63 - 1, pointer="/roadmap/samples")


# -- giant strings ------------------------------------------------------------------------------
def test_five_megabyte_name_near_the_body_limit_is_422(hostile):
    body = json.dumps(field_body("blob", name="n" * 5_000_000)).encode()
    assert 0.75 * HOSTILE_LIMITS["max_body_bytes"] < len(body) < HOSTILE_LIMITS["max_body_bytes"]
    with peak_rss_growth() as growth:
        r = hostile.post("/v1/fields", content=body, headers=JSON)
    assert_clear(r, 422, "validation_error", "/name", "at most 200 characters", pointer="/name")
    assert growth[0] < MEMORY_BUDGET, f"peak RSS grew by {growth[0] / MIB:.0f} MiB"


def test_five_megabyte_enum_value_is_422_without_echoing_it(hostile, field_id):
    from service.routes.common import BODY_OVERHEAD

    r = hostile.post(f"/v1/fields/{field_id}/plan", json=plan_body(planner="x" * 200_000))
    assert_clear(r, 422, "validation_error", "/planner", "social", pointer="/planner")
    # Five megabytes are more than a plan's body can need: refused before parsing.
    r = hostile.post(f"/v1/fields/{field_id}/plan", json=plan_body(planner="x" * 5_000_000))
    body = assert_limit(r, "request body bytes", BODY_OVERHEAD, pointer=None)
    assert "xxxx" not in r.text and body["actual"] > BODY_OVERHEAD


def test_giant_name_beyond_the_body_limit_is_413(hostile):
    body = json.dumps(field_body("blob", name="n" * 7_000_000)).encode()
    r = hostile.post("/v1/fields", content=body, headers=JSON)
    assert_limit(r, "request body bytes", HOSTILE_LIMITS["max_body_bytes"], len(body))


def test_giant_streamed_body_beyond_the_limit_is_413_without_reading_it_all(hostile):
    """No Content-Length (chunked): the service stops once the limit is passed."""
    sent = 0

    def chunks():
        nonlocal sent
        yield b'{"name": "'
        for _ in range(64):  # up to 64 MiB, far beyond the limit
            sent += MIB
            yield b"n" * MIB
        yield b'"}'

    with peak_rss_growth() as growth:
        r = hostile.post("/v1/fields", content=chunks(), headers=JSON)
    body = assert_limit(r, "request body bytes", HOSTILE_LIMITS["max_body_bytes"])
    assert body["actual"] > HOSTILE_LIMITS["max_body_bytes"]
    assert growth[0] < MEMORY_BUDGET, f"peak RSS grew by {growth[0] / MIB:.0f} MiB"


def test_giant_text_tracks_beyond_the_limit_is_413(hostile):
    text = b"0 1 1.0 2.0\n" * (7 * MIB // 12)
    r = hostile.post("/v1/fields:estimate?frame_interval=0.4", content=text,
                     headers={"content-type": "text/plain"})
    assert_limit(r, "request body bytes", HOSTILE_LIMITS["max_body_bytes"], len(text))


# -- wrong and lying content types ------------------------------------------------------------
@pytest.mark.parametrize("content_type", ["text/plain", "multipart/form-data; boundary=x",
                                          "application/x-www-form-urlencoded",
                                          "application/xml", ""])
def test_non_json_content_type_to_plan_is_415(hostile, field_id, content_type):
    body = json.dumps(plan_body()).encode()
    r = hostile.post(f"/v1/fields/{field_id}/plan", content=body,
                     headers={"content-type": content_type})
    assert_clear(r, 415, "unsupported_media_type", "application/json")


@pytest.mark.parametrize("content_type", ["text/plain", "image/png", "application/xml"])
def test_unsupported_content_type_to_upload_is_415(hostile, content_type):
    r = hostile.post("/v1/fields", content=json.dumps(field_body()).encode(),
                     headers={"content-type": content_type})
    assert_clear(r, 415, "unsupported_media_type", "application/json", "npz")


def test_unsupported_content_type_to_estimate_is_415(hostile):
    r = hostile.post("/v1/fields:estimate", content=b"<tracks/>",
                     headers={"content-type": "application/xml"})
    assert_clear(r, 415, "unsupported_media_type", "application/json", "text/csv")


BINARY = {
    "npz": field_npz(),
    "png": b"\x89PNG\r\n\x1a\n" + bytes(200),
    "bytes": bytes(range(256)) * 4,
}


@pytest.mark.parametrize("path", ["/v1/fields", "/v1/fields:estimate"])
@pytest.mark.parametrize("kind", sorted(BINARY))
def test_binary_body_declared_json_is_malformed_json(hostile, path, kind):
    r = hostile.post(path, content=BINARY[kind], headers=JSON)
    assert_clear(r, 400, "malformed_json", "not valid json")


@pytest.mark.parametrize("kind", [
    pytest.param("npz"),
    pytest.param("png"),
    "bytes",
])
def test_binary_body_declared_json_to_plan_is_malformed_json(hostile, field_id, kind):
    r = hostile.post(f"/v1/fields/{field_id}/plan", content=BINARY[kind], headers=JSON)
    assert_clear(r, 400, "malformed_json", "not valid json")


def test_binary_body_declared_json_to_plan_is_a_400_problem(hostile, field_id):
    for data in BINARY.values():
        r = hostile.post(f"/v1/fields/{field_id}/plan", content=data, headers=JSON)
        assert_problem(r, 400)


def test_json_body_declared_npz_is_malformed_npz(hostile):
    r = hostile.post("/v1/fields", content=json.dumps(field_body()).encode(), headers=NPZ)
    assert_clear(r, 400, "malformed_npz", "not a readable .npz")


# -- truncated bodies -------------------------------------------------------------------------
@pytest.mark.parametrize("fraction", [0.01, 0.5, 0.99])
def test_truncated_json_upload_is_malformed_saying_where(hostile, fraction):
    text = json.dumps(field_body()).encode()
    cut = text[:int(len(text) * fraction)]
    r = hostile.post("/v1/fields", content=cut, headers=JSON)
    assert_clear(r, 400, "malformed_json", "not valid json", "char")


@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.9])
def test_truncated_json_plan_is_malformed_saying_where(hostile, field_id, fraction):
    text = json.dumps(plan_body()).encode()
    cut = text[:max(1, int(len(text) * fraction))]
    r = hostile.post(f"/v1/fields/{field_id}/plan", content=cut, headers=JSON)
    assert_clear(r, 400, "malformed_json", "not valid json", "position")


def test_truncated_json_estimate_is_malformed(hostile):
    text = json.dumps({"tracks": TRACKS}).encode()
    r = hostile.post("/v1/fields:estimate", content=text[:len(text) // 2], headers=JSON)
    assert_clear(r, 400, "malformed_json", "not valid json")


@pytest.mark.parametrize("fraction", [0.05, 0.5, 0.95])
def test_truncated_npz_is_malformed(hostile, fraction):
    data = field_npz()
    r = hostile.post("/v1/fields", content=data[:int(len(data) * fraction)], headers=NPZ)
    assert_clear(r, 400, "malformed_npz", ".npz")


def test_npz_with_a_truncated_member_is_malformed(hostile):
    """The archive is intact but density.npy holds fewer values than its header declares."""
    members = small_members()
    members["density.npy"] = members["density.npy"][:-80]
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    r = hostile.post("/v1/fields", content=buffer.getvalue(), headers=NPZ)
    assert_clear(r, 400, "malformed_npz", "cannot be read")


#: parse_npz_field catches ValueError, OSError, BadZipFile and EOFError around np.load, but
#: a corrupt deflate stream raises zlib.error (none of those).
CORRUPT_DEFLATE = ("bug: a corrupt deflate stream in an .npz member raises zlib.error, not "
                   "caught -> 500; service/convert.py parse_npz_field should catch zlib.error "
                   "(400 malformed_npz)")


def test_npz_with_a_corrupted_member_is_malformed(hostile):
    """Flipped bytes in the middle of the compressed data (an inflate error)."""
    data = bytearray(field_npz())
    with zipfile.ZipFile(io.BytesIO(bytes(data))) as archive:
        info = archive.getinfo("density.npy")
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    for i in range(start + 10, start + min(info.compress_size, 60)):
        data[i] ^= 0xFF
    r = hostile.post("/v1/fields", content=bytes(data), headers=NPZ)
    assert_clear(r, 400, "malformed_npz", "cannot be read")


# -- zip bombs ----------------------------------------------------------------------------------
def test_npz_declaring_a_huge_uncompressed_size_is_refused_before_inflating(hostile):
    """A small member whose zip entry claims almost 4 GiB."""
    data = patch_declared_size(field_npz(), "density.npy", 0xFFFF_FFF0)
    with peak_rss_growth() as growth:
        r = hostile.post("/v1/fields", content=data, headers=NPZ)
    body = assert_limit(r, "uncompressed .npz bytes", NPZ_DECLARED_LIMIT)
    assert body["actual"] >= 0xFFFF_FFF0
    assert growth[0] < MEMORY_BUDGET, f"peak RSS grew by {growth[0] / MIB:.0f} MiB"


def test_npz_that_inflates_to_300_mb_is_refused_before_inflating(hostile, bomb):
    with peak_rss_growth() as growth:
        started = time.perf_counter()
        r = hostile.post("/v1/fields", content=bomb, headers=NPZ)
        seconds = time.perf_counter() - started
    body = assert_limit(r, "uncompressed .npz bytes", NPZ_DECLARED_LIMIT)
    assert body["actual"] > 300 * MIB
    assert growth[0] < MEMORY_BUDGET, f"peak RSS grew by {growth[0] / MIB:.0f} MiB"
    assert seconds < 5, f"took {seconds:.1f} s: was the archive inflated?"


def test_npz_bomb_that_lies_about_its_size_is_cut_off(hostile, bomb):
    """The zip entry declares 4 KB but the data inflates to 300 MB: reading stops at the
    declared size (then the CRC or the array length does not match)."""
    data = patch_declared_size(bomb, "density.npy", 4096)
    with peak_rss_growth() as growth:
        r = hostile.post("/v1/fields", content=data, headers=NPZ)
    assert_clear(r, 400, "malformed_npz", "cannot be read", "density")
    assert growth[0] < MEMORY_BUDGET, f"peak RSS grew by {growth[0] / MIB:.0f} MiB"


#: parse_npz_field loads every array before looking at shapes: np.load allocates the shape a
#: .npy header declares, so a few hundred bytes declaring (10**8, 10**8) float64 (80 PB,
#: beyond any address space whatever the overcommit policy) raise MemoryError, which is not
#: among the exceptions caught.
NPY_SHAPE_BOMB = ("bug: a .npy header declaring a huge shape makes np.load raise MemoryError "
                  "(not caught) -> 500; service/convert.py parse_npz_field should read the "
                  "headers first and refuse shapes over max_grid_cells (413)")


@pytest.mark.parametrize("member", ["density", "bounds"])
def test_npy_header_declaring_a_huge_shape_is_refused(hostile, member):
    members = small_members()
    members[member + ".npy"] = npy_header((10**8, 10**8)) + bytes(64)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    with peak_rss_growth() as growth:
        r = hostile.post("/v1/fields", content=buffer.getvalue(), headers=NPZ)
    assert r.status_code in (400, 413), r.text
    assert_clear(r, r.status_code, None, member)
    assert growth[0] < MEMORY_BUDGET, f"peak RSS grew by {growth[0] / MIB:.0f} MiB"


def test_npy_header_declaring_a_large_shape_with_little_data_is_refused(hostile):
    """(20000, 20000) float64 would be 3.2 GB; the member has 64 bytes of it. (np.load
    reserves the declared size untouched; under strict overcommit that is the MemoryError of
    the test above.)"""
    members = small_members()
    members["density.npy"] = npy_header((20_000, 20_000)) + bytes(64)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    with peak_rss_growth() as growth:
        r = hostile.post("/v1/fields", content=buffer.getvalue(), headers=NPZ)
    assert r.status_code in (400, 413), r.text
    assert_clear(r, r.status_code, None,
                 "cannot be read" if r.status_code == 400 else "grid cells")
    assert growth[0] < MEMORY_BUDGET, f"peak RSS grew by {growth[0] / MIB:.0f} MiB"


# -- pickles ------------------------------------------------------------------------------------
class _Trap:
    """Unpickling this creates ``path``: proof that the service ran pickle."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.mark.parametrize("member", ["density", "name", "extra"])
def test_npz_with_pickled_objects_is_refused_unopened(hostile, tmp_path, member):
    marker = tmp_path / "unpickled"
    arrays: dict[str, Any] = {"bounds": np.asarray(BOUNDS), **grids()}
    arrays[member] = np.array([_Trap(str(marker)), None], dtype=object)
    data = npz_bytes(arrays)
    r = hostile.post("/v1/fields", content=data, headers=NPZ)
    assert_clear(r, 400, "malformed_npz", "allow_pickle")
    assert not marker.exists(), "the service unpickled an uploaded object"


# -- a polygon with a million vertices --------------------------------------------------------
@pytest.fixture(scope="module")
def million_vertex_json() -> bytes:
    return million_vertex_body()


def million_vertex_body() -> bytes:
    ring = [[i % 7, (i // 7) % 5] for i in range(1_000_000)]
    ring.append(ring[0])
    body = field_body("blob", obstacles={"type": "Polygon", "coordinates": [ring]})
    return json.dumps(body, separators=(",", ":")).encode()


def test_polygon_with_a_million_vertices_is_413_naming_the_limit(hostile, million_vertex_json):
    data = million_vertex_json
    assert len(data) < HOSTILE_LIMITS["max_body_bytes"], len(data)
    r = hostile.post("/v1/fields", content=data, headers=JSON)
    assert_limit(r, "obstacle vertices", HOSTILE_LIMITS["max_obstacle_vertices"], 1_000_001,
                 pointer="/obstacles")


#: check_size counts vertices only after the body was parsed, validated into pydantic models,
#: dumped again and turned into shapely geometries: a 6 MB polygon costs ~380 MiB at peak
#: (and ~5-9 s), so the default 64 MiB body limit allows a multi-GB request.
VERTEX_LIMIT_LATE = ("bug: obstacle vertices are counted after full validation and shapely "
                     "construction (service/convert.py _field_from_upload/check_size): ~380 "
                     "MiB peak for a 6 MB polygon; count them on the parsed JSON first")


def test_polygon_with_a_million_vertices_is_refused_in_bounded_memory(hostile,
                                                                     million_vertex_json):
    data = million_vertex_json
    with peak_rss_growth() as growth:
        r = hostile.post("/v1/fields", content=data, headers=JSON)
    assert r.status_code == 413, r.text
    assert growth[0] < MEMORY_BUDGET, f"peak RSS grew by {growth[0] / MIB:.0f} MiB"


def test_npz_polygon_with_a_million_vertices_is_413(hostile):
    """The same polygon as GeoJSON text in a .npz: small compressed, refused by size."""
    ring = [[i % 7, (i // 7) % 5] for i in range(1_000_000)]
    ring.append(ring[0])
    arrays: dict[str, Any] = {"bounds": np.asarray(BOUNDS), **grids()}
    arrays["obstacles"] = np.array(json.dumps({"type": "Polygon", "coordinates": [ring]},
                                              separators=(",", ":")))
    data = npz_bytes(arrays)
    assert len(data) < HOSTILE_LIMITS["max_body_bytes"]
    r = hostile.post("/v1/fields", content=data, headers=NPZ)
    body = assert_clear(r, 413, "limit_exceeded", "split the request")
    assert body["limit"] in ("uncompressed .npz bytes", "obstacle vertices"), body


# -- batches, matrices, points, tracks, grids over their limits ---------------------------------
def test_batch_over_max_batch_is_413_naming_the_limit(hostile, field_id):
    pairs = [{"start": [1, 1], "goal": [9, 9]}] * 9
    r = hostile.post(f"/v1/fields/{field_id}/plans", json={"pairs": pairs})
    assert_limit(r, "pairs per batch", 8, 9, pointer="/pairs")


def test_batch_far_over_max_batch_is_413_quickly(hostile, field_id):
    from service.routes.common import body_budget
    pairs = [{"start": [1, 1], "goal": [9, 9]}] * 50_000
    started = time.perf_counter()
    r = hostile.post(f"/v1/fields/{field_id}/plans", json={"pairs": pairs})
    # 50,000 pairs need far more bytes than 8 pairs may: refused by size, before parsing.
    assert_limit(r, "request body bytes", body_budget(2 * 8), pointer=None)
    assert time.perf_counter() - started < 10
    pairs = [{"start": [1, 1], "goal": [9, 9]}] * 100  # within the bytes, over the count
    r = hostile.post(f"/v1/fields/{field_id}/plans", json={"pairs": pairs})
    assert_limit(r, "pairs per batch", 8, 100, pointer="/pairs")


def test_matrix_over_max_matrix_cells_is_413_naming_the_limit(hostile, field_id):
    points = [[1 + i, 1] for i in range(6)]
    r = hostile.post(f"/v1/fields/{field_id}/matrix", json={"starts": points, "goals": points})
    assert_limit(r, "matrix cells (starts x goals)", 32, 36, pointer="/starts")


def test_matrix_of_a_million_cells_is_413_before_any_work(hostile, field_id):
    points = [[1 + (i % 8), 1 + (i // 8) % 8] for i in range(1000)]
    with peak_rss_growth() as growth:
        started = time.perf_counter()
        r = hostile.post(f"/v1/fields/{field_id}/matrix",
                         json={"starts": points, "goals": points})
        seconds = time.perf_counter() - started
    assert_limit(r, "matrix cells (starts x goals)", 32, 1_000_000, pointer="/starts")
    assert seconds < 5 and growth[0] < MEMORY_BUDGET


def test_point_query_over_max_points_is_413_naming_the_limit(hostile, field_id):
    r = hostile.post(f"/v1/fields/{field_id}/invasiveness",
                     json={"points": [[5, 5]] * 65})
    assert_limit(r, "points", 64, 65, pointer="/points")


def test_estimate_over_max_tracks_is_413_naming_the_limit(hostile):
    tracks = [dict(TRACKS[0], id=i) for i in range(51)]
    r = hostile.post("/v1/fields:estimate", json={"tracks": tracks})
    assert_limit(r, "tracks per estimate", 50, 51, pointer="/tracks")


#: The estimate route never applies max_grid_cells: core's _Grid only refuses grids over 4M
#: nodes, so a client can store a field far larger than an upload may be.
ESTIMATE_GRID_UNLIMITED = ("bug: fields:estimate ignores max_grid_cells (only core's 4M-node "
                           "cap applies): 101 x 101 nodes are stored with max_grid_cells 2500 "
                           "(service/routes/estimates.py _estimate)")


def test_estimate_grid_over_max_grid_cells_is_413_naming_the_limit(hostile):
    r = hostile.post("/v1/fields:estimate", json={"tracks": TRACKS, "bounds": [0, 0, 100, 100],
                                                  "cell_size": 1, "bandwidth": 1})
    assert_limit(r, "grid cells (nx * ny)", 2500, 101 * 101)


def test_roadmap_over_max_samples_is_413_naming_the_limit(hostile, field_id):
    r = hostile.post(f"/v1/fields/{field_id}/roadmaps", json={"samples": 2001})
    assert_limit(r, "roadmap samples", 2000, 2001, pointer="/samples")


@pytest.mark.parametrize("encoding", ["json", "npz"])
def test_grid_over_max_grid_cells_is_413_naming_the_limit(hostile, encoding):
    if encoding == "json":
        r = hostile.post("/v1/fields", json=field_body("blob", shape=(51, 51)))
    else:
        r = hostile.post("/v1/fields", content=field_npz("blob", shape=(51, 51)), headers=NPZ)
    assert_limit(r, "grid cells (nx * ny)", 2500, 2601, pointer="/density")


def test_grids_of_different_shapes_over_the_limit_name_the_grid(hostile):
    """A small density but a huge variance: refused, naming what is wrong."""
    body = field_body("blob")
    body["variance"] = [[0.25] * 60 for _ in range(60)]
    r = hostile.post("/v1/fields", json=body)
    assert r.status_code in (413, 422), r.text
    assert_clear(r, r.status_code, None, "variance" if r.status_code == 422 else "grid")


def test_the_service_still_answers_after_the_hostile_bodies(hostile, field_id):
    """After a few of the above in one app, ordinary requests still work."""
    hostile.post("/v1/fields", content=NESTED, headers=JSON)
    hostile.post("/v1/fields", content=patch_declared_size(field_npz(), "density.npy",
                                                           0xFFFF_FFF0), headers=NPZ)
    r = hostile.post(f"/v1/fields/{field_id}/plan", json=plan_body())
    assert r.status_code == 200, r.text
    assert hostile.get("/readyz").status_code == 200
