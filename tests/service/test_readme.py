"""The README's worked example, run as pasted against a live server, so the front door cannot rot.

The ```sh blocks of the README's "Worked example (curl)" section are read from README.md and
run one after the other with bash, as a reader would paste them, against a real
``crowdpath serve`` with the demo fields (``make run`` serves ``--demo``); the only change
made to them is the address (``localhost:8000`` becomes the test server's port) and a
``-w`` that has curl print the status code after the body. Each answer is checked against
the ```json block that follows its command in the README: the status (a ``"status"`` member
there, else 2xx), every member name the README shows (anywhere in the answer), every id it
shows, and the values of the members it shows (numbers to the digits shown, strings exactly;
elided lists and objects are not compared). A wrong path, id, body or figure in the README
fails here.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from decimal import Decimal

import httpx
import pytest

from tests.service.servers import ROOT, ServeProcess, wait_for

README = ROOT / "README.md"
SECTION = "## Worked example (curl)"
#: Where the README's commands send their requests (``make run``'s default address).
README_ADDRESS = "localhost:8000"
#: Longest wait for /readyz (the kernels load from their cache; make test warms it first).
READY_SECONDS = 300.0
COMMAND_SECONDS = 180.0


def worked_example(text: str, section: str | None = SECTION) -> list[tuple[str, str | None]]:
    """The section's ```sh blocks in order (the whole text's if ``section`` is None), each
    with the ```json block that follows it (None when another command or the section's end
    comes first)."""
    if section is not None:
        start = text.index(section) + len(section)
        end = text.find("\n## ", start)
        text = text[start:end if end >= 0 else len(text)]
    blocks = re.findall(r"^```(\w*)\n(.*?)^```", text, flags=re.DOTALL | re.MULTILINE)
    pairs: list[tuple[str, str | None]] = []
    for language, body in blocks:
        if language == "sh":
            pairs.append((body, None))
        elif language == "json" and pairs and pairs[-1][1] is None:
            pairs[-1] = (pairs[-1][0], body)
    return pairs


def names(value: object) -> set[str]:
    """Every member name anywhere in a JSON value."""
    if isinstance(value, dict):
        return set(value) | {n for v in value.values() for n in names(v)}
    if isinstance(value, list):
        return {n for v in value for n in names(v)}
    return set()


def shown_names(expected: str) -> set[str]:
    return set(re.findall(r'"(\w+)"\s*:', expected))


def shown_ids(expected: str) -> set[str]:
    return set(re.findall(r'"id"\s*:\s*"([0-9a-f]{32})"', expected))


def shown_status(expected: str | None) -> int | None:
    match = re.search(r'"status"\s*:\s*(\d{3})', expected or "")
    return int(match.group(1)) if match else None


def shown_answer(expected: str) -> object:
    """The README's answer as JSON: its elisions (``, ...`` and ``{...}``) left out."""
    text = re.sub(r",\s*\.\.\.", "", expected)
    # Decimal keeps the digits shown (18.80 has two).
    return json.loads(re.sub(r"\{\s*\.\.\.\s*\}", "{}", text), parse_float=Decimal)


def disagreements(shown: object, answer: object, where: str = "") -> list[str]:
    """Where the answer differs from a member the README shows: numbers to the digits shown
    (the README rounds), other scalars exactly; lists are not compared member by member
    (they are elided), except that the ids they show are checked apart."""
    if isinstance(shown, dict):
        if not isinstance(answer, dict):
            return [f"{where or '/'}: {answer!r} is not an object"]
        return [d for key, value in shown.items() if key in answer
                for d in disagreements(value, answer[key], f"{where}/{key}")]
    if isinstance(shown, bool) or shown is None or isinstance(shown, str):
        elided = isinstance(shown, str) and "..." in shown
        return [] if elided or shown == answer else [f"{where}: {answer!r}, shown {shown!r}"]
    if isinstance(shown, (int, Decimal)):
        exponent = shown.as_tuple().exponent if isinstance(shown, Decimal) else 0
        decimals = -exponent if isinstance(exponent, int) else 0
        close = isinstance(answer, (int, float)) and not isinstance(answer, bool) and (
            abs(answer - float(shown)) <= 0.5 * 10.0 ** -decimals + 1e-9)
        return [] if close else [f"{where}: {answer!r}, shown {shown}"]
    return []


def ids(value: object) -> set[str]:
    if isinstance(value, dict):
        own = {value["id"]} if isinstance(value.get("id"), str) else set()
        return own | {i for v in value.values() for i in ids(v)}
    if isinstance(value, list):
        return {i for v in value for i in ids(v)}
    return set()


def run(command: str, address: str) -> tuple[int, object]:
    assert command.lstrip().startswith("curl "), command
    assert README_ADDRESS in command, f"the README's command no longer goes to {README_ADDRESS}"
    command = command.replace(README_ADDRESS, address)
    command = command.replace("curl -s", "curl -s -w '\\n%{http_code}'", 1)
    done = subprocess.run(["bash", "-c", command], capture_output=True, text=True, check=False,
                          timeout=COMMAND_SECONDS)
    assert done.returncode == 0, (command, done.stderr)
    body, _, status = done.stdout.rpartition("\n")
    return int(status), json.loads(body)


def test_the_readme_example_has_its_commands_and_answers():
    pairs = worked_example(README.read_text())
    assert len(pairs) >= 5, pairs
    assert sum(expected is not None for _, expected in pairs) >= 4


def test_the_readme_links_into_the_docs_exist():
    text = README.read_text()
    links = re.findall(r"\]\(((?:docs/)[^)#\s]+)(?:#[^)]*)?\)", text)
    assert links, "the README has no links into docs/"
    for link in links:
        assert (ROOT / link).is_file(), f"README.md links to {link}, which does not exist"


def ready(url: str) -> bool | None:
    try:
        return httpx.get(url + "/readyz", timeout=30.0).status_code == 200 or None
    except httpx.HTTPError:  # busy loading the kernels
        return None


@pytest.fixture(scope="module")
def demo_server(tmp_path_factory):
    base = tmp_path_factory.mktemp("readme")
    # PYTHONPATH: serve this checkout's code whatever the venv's editable install points at.
    server = ServeProcess(base / "store", base / "server.log",
                          env={"CROWDPATH_DEMO": "true", "PYTHONPATH": str(ROOT)})
    server.start()
    try:
        wait_for(lambda: ready(server.url), READY_SECONDS, interval=0.5, what="/readyz")
        yield server
    finally:
        server.stop()


@pytest.mark.skipif(shutil.which("curl") is None,
                    reason="the README's example needs curl (.ci/system-packages installs it)")
def test_the_readme_worked_example_answers_as_it_says(demo_server):
    address = demo_server.url.removeprefix("http://")
    for command, expected in worked_example(README.read_text()):
        status, answer = run(command, address)
        want = shown_status(expected)
        if want is not None:
            assert status == want, (command, status, answer)
        else:
            assert 200 <= status < 300, (command, status, answer)
        if expected is None:
            continue
        missing = shown_names(expected) - names(answer)
        assert not missing, (command, f"the README shows {sorted(missing)}", answer)
        unknown = shown_ids(expected) - ids(answer)
        assert not unknown, (command, f"the README shows ids {sorted(unknown)}", answer)
        wrong = disagreements(shown_answer(expected), answer)
        assert not wrong, (command, "the README shows other values", wrong)


def test_a_broken_example_fails_the_checks():
    """The checks bite: a README answer that names a member or an id the answer lacks."""
    answer = {"items": [{"id": "0" * 32, "name": "density"}], "next": None}
    assert shown_names('{"items": [{"id": "x", "name": "y", "bounds": 1}]}') - names(answer) \
        == {"bounds"}
    assert shown_ids('{"id": "%s"}' % ("1" * 32)) - ids(answer) == {"1" * 32}
    assert shown_status('{"status":422}') == 422
    shown = shown_answer('{"a": 1.20, "p": [[1, 2], ...], "q": {...}, "r": {"s": 2, ...}}')
    assert shown == {"a": Decimal("1.20"), "p": [[1, 2]], "q": {}, "r": {"s": 2}}
    assert disagreements(shown, {"a": 1.2049, "r": {"s": 2}}) == []
    assert disagreements(shown, {"a": 1.21, "r": {"s": 3}}) == [
        "/a: 1.21, shown 1.20", "/r/s: 3, shown 2"]
