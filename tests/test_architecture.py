"""Dependency rules: core is a plain library that never reaches into the service layer, and
FastAPI's internals are read in one module of the service."""

from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN_IN_CORE = {"service", "fastapi", "pydantic", "pydantic_settings", "starlette",
                     "uvicorn", "sqlite3", "httpx"}


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_core_never_imports_the_service_or_web_stack():
    for path in (ROOT / "core").rglob("*.py"):
        bad = imported_modules(path) & FORBIDDEN_IN_CORE
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_core_never_reads_the_environment():
    for path in (ROOT / "core").rglob("*.py"):
        text = path.read_text()
        assert "os.environ" not in text and "getenv" not in text, path.name


#: FastAPI's modules whose contents it does not promise between releases (its documented
#: API is ``fastapi`` itself and a few public modules: security, testclient, staticfiles,
#: openapi.docs, exceptions).
FASTAPI_INTERNAL_MODULES = ("fastapi.routing", "fastapi.dependencies", "fastapi._compat",
                            "fastapi.utils")
#: Names of FastAPI's internals that only service/fastapi_internals.py may touch.
FASTAPI_INTERNAL_NAMES = ("iter_route_contexts", "middleware_stack", "original_route",
                          "get_route_handler", ".dependant", "Dependant")
INTERNALS = ROOT / "service" / "fastapi_internals.py"


def test_fastapi_internals_are_read_in_one_module():
    """The direct routes, the key gate and the router's front lean on FastAPI's internals:
    only service/fastapi_internals.py reaches them, so that a FastAPI release is checked
    in one place (and its supported versions are named there)."""
    for path in (ROOT / "service").rglob("*.py"):
        if path == INTERNALS:
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                assert not node.module.startswith(FASTAPI_INTERNAL_MODULES), (
                    f"{path.relative_to(ROOT)} imports {node.module}: go through "
                    "service/fastapi_internals.py")
        code = "\n".join(line.split("#")[0] for line in path.read_text().splitlines())
        for name in FASTAPI_INTERNAL_NAMES:
            assert name not in code, f"{path.relative_to(ROOT)} uses {name!r}"


def test_the_declared_fastapi_bound_is_the_one_the_internals_support():
    from importlib.metadata import version

    from service.fastapi_internals import FASTAPI_VERSIONS

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = [d for d in project["dependencies"] if re.match(r"fastapi\s*[<>=!~]", d)]
    assert [d.replace(" ", "") for d in declared] == [f"fastapi{FASTAPI_VERSIONS}"]
    installed = release(version("fastapi"))
    low, high = (release(part.strip(" <>=")) for part in FASTAPI_VERSIONS.split(","))
    assert low <= installed < high, (version("fastapi"), FASTAPI_VERSIONS)


def release(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in re.findall(r"\d+", text)[:3])
