"""The dependency direction of DESIGN.md, and the one-clock rule, checked on the source."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FORBIDDEN = {
    "algorithms": {"asyncio", "fastapi", "uvicorn", "server", "drivers", "simulators", "can"},
    "drivers": {"server", "simulators", "fastapi", "uvicorn"},
    "simulators": {"server", "fastapi", "uvicorn"},
}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_dependencies_point_one_way(package: str) -> None:
    offenders = {
        str(path.relative_to(ROOT)): sorted(_imports(path) & FORBIDDEN[package])
        for path in (ROOT / package).rglob("*.py")
    }
    assert {k: v for k, v in offenders.items() if v} == {}


def test_no_wall_clock_outside_the_clock_modules() -> None:
    pattern = re.compile(r"\btime\.(time|sleep|monotonic|perf_counter)\(")
    allowed = {"drivers/clock.py", "simulators/clock.py"}
    offenders = []
    for package in ("algorithms", "drivers", "simulators", "server"):
        for path in (ROOT / package).rglob("*.py"):
            rel = str(path.relative_to(ROOT))
            if rel in allowed or "clock" in path.name:
                continue
            if pattern.search(path.read_text(encoding="utf-8")):
                offenders.append(rel)
    assert offenders == []
