"""The dependency rules of docs/architecture.md ("Dependency rules"), read from the imports.

Every import statement of every module is parsed (``ast``), top-level and local
ones alike, so a lazy import inside a function counts too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = ("hks", "synthetic", "api_schemas", "jobs", "service", "worker", "hks_client")
WEB_OR_REDIS = ("fastapi", "starlette", "uvicorn", "pydantic", "httpx", "redis", "rq", "orjson")


def imports_of(package: str) -> list[tuple[str, str]]:
    """``(module file, imported module)`` for every import in ``package`` (absolute names)."""
    out: list[tuple[str, str]] = []
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT)
        parts = list(rel.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        for node in ast.walk(ast.parse(path.read_text(), filename=str(rel))):
            if isinstance(node, ast.Import):
                out += [(str(rel), a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: resolve against the module's package
                    is_pkg = path.name == "__init__.py"
                    base = parts if is_pkg else parts[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    name = ".".join([*base, node.module] if node.module else base)
                else:
                    name = node.module or ""
                out.append((str(rel), name))
    return out


def top(name: str) -> str:
    return name.split(".")[0]


def violations(package: str, forbidden: tuple[str, ...]) -> list[str]:
    return [f"{f} imports {m}" for f, m in imports_of(package) if top(m) in forbidden]


def test_the_parser_sees_imports() -> None:
    # guard against a rule that passes because nothing was read
    assert ("service/app.py", "service.routes") in imports_of("service")
    assert any(m == "hks.errors" for _, m in imports_of("hks"))


def test_the_core_imports_nothing_of_ours_nor_web_nor_redis() -> None:
    assert violations("hks", tuple(p for p in OURS if p != "hks") + WEB_OR_REDIS) == []


def test_synthetic_parts_depend_on_the_core_only() -> None:
    assert violations("synthetic", tuple(p for p in OURS if p not in ("hks", "synthetic"))) == []


@pytest.mark.parametrize(("package", "forbidden"), [("service", "worker"), ("worker", "service")])
def test_service_and_worker_do_not_import_each_other(package: str, forbidden: str) -> None:
    assert violations(package, (forbidden,)) == []


def test_jobs_imports_neither_service_nor_worker() -> None:
    assert violations("jobs", ("service", "worker", "hks_client")) == []


def test_wire_models_are_a_leaf() -> None:
    assert violations("api_schemas", ("hks", "jobs", "service", "worker", "hks_client")) == []
