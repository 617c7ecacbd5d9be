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


# -- no import cycles ------------------------------------------------------------------------
def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_checking_block(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def imports_of(path: Path, modules: set[str]) -> set[str]:
    """The modules of ``modules`` that ``path`` imports anywhere (inside functions too),
    each import resolved to the deepest module it names. Imports under ``if TYPE_CHECKING``
    are left out: they never run, and a module's type hints may name the class that calls
    it (the planner and the parts it delegates to)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text())
    skipped = {id(n) for block in ast.walk(tree) if _type_checking_block(block)
               for n in ast.walk(block)}
    found: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parent, base] if base else parent)
            targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
        else:
            continue
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def import_cycles() -> list[list[str]]:
    """Every set of modules of core/ and service/ that import each other in a ring (the
    strongly connected components of the import graph with more than one module)."""
    import numpy as np
    from scipy.sparse import coo_array
    from scipy.sparse.csgraph import connected_components

    paths = {module_name(p): p for top in ("core", "service") for p in (ROOT / top).rglob("*.py")}
    names = sorted(paths)
    index = {n: i for i, n in enumerate(names)}
    pairs = [(index[a], index[b]) for a in names for b in imports_of(paths[a], set(paths))]
    rows, cols = np.array(pairs, dtype=np.int64).reshape(-1, 2).T
    graph = coo_array((np.ones(len(rows)), (rows, cols)), shape=(len(names), len(names)))
    _, label = connected_components(graph, directed=True, connection="strong")
    rings = [np.flatnonzero(label == c) for c in np.unique(label)]
    return [[names[i] for i in ring] for ring in rings if len(ring) > 1]


def test_no_module_of_core_or_the_service_imports_itself_through_others():
    assert import_cycles() == []


def test_the_cycle_finder_finds_a_ring(tmp_path, monkeypatch):
    """The finder itself, on a made-up tree: a -> b -> c -> a is one ring, d outside it."""
    for name, body in {"a": "from core import b", "b": "import core.c",
                       "c": "def f():\n    from core.a import x", "d": "from core import a"}.items():
        (tmp_path / "core").mkdir(exist_ok=True)
        (tmp_path / "core" / f"{name}.py").write_text(body + "\n")
    (tmp_path / "service").mkdir()
    monkeypatch.setattr(__import__(__name__, fromlist=["ROOT"]), "ROOT", tmp_path)
    assert import_cycles() == [["core.a", "core.b", "core.c"]]


def test_core_modules_import_core_packages_only_downward():
    """The packages of core stand in layers: a module imports only from its own package and
    the packages below it (compute < field < cost < roadmap < search < plan < estimate <
    site < paper; errors at the bottom, warmup and the curated core/__init__ at the top)."""
    layers = ["errors", "compute", "field", "cost", "roadmap", "search", "plan", "estimate",
              "site", "paper", "warmup"]
    modules = {module_name(p) for p in (ROOT / "core").rglob("*.py")}
    for path in (ROOT / "core").rglob("*.py"):
        name = module_name(path)
        if name == "core":
            continue
        own = layers.index(name.split(".")[1])
        for target in imports_of(path, modules):
            if target == "core":
                continue
            assert layers.index(target.split(".")[1]) <= own, f"{name} imports {target}"


def test_planning_routes_ask_the_runtimes_planning_query_and_format():
    """A planning route is parse, one call, format: it reaches planners only through
    ``rt.planning(...)`` (service/planning_query.py), which resolves options, roadmaps and
    where the work runs. Only the picture route, a GET of query parameters, plans itself."""
    reaching = ("planner", "cached_planner", "ready_params", "roadmap_params_of")
    for path in (ROOT / "service" / "routes").glob("*.py"):
        if path.name == "render.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr in reaching:
                raise AssertionError(f"{path.name}:{node.lineno} calls .{node.attr} itself")
