"""The import rules of docs/conventions.md ("Imports point down only"), read from every
module's source: each folder's imports, at module level or inside a function, of the
toolkit's other folders."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FORBIDDEN = {
    "core": {"sim", "real", "plan", "model", "calib", "tools"},
    "model": {"sim", "real", "calib", "plan", "tools"},
    "calib": {"sim", "real", "plan", "model", "tools"},
    "plan": {"sim", "real", "tools"},
    "sim": {"real", "tools"},
    "real": {"sim", "tools"},
}
"""Each folder and the toolkit folders it must not import (the docs' diagram and list)."""


def imported_folders(path: Path) -> list[tuple[int, str]]:
    """``(line, folder)`` of every ``more.<folder>`` that ``path`` imports."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            # `from more import sim` names the folder among the imported names
            names = (
                [f"more.{a.name}" for a in node.names] if node.module == "more" else [node.module]
            )
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] == "more" and len(parts) > 1:
                out.append((node.lineno, parts[1]))
    return out


@pytest.mark.parametrize("folder", sorted(FORBIDDEN))
def test_imports_point_down_only(folder: str) -> None:
    files = sorted((ROOT / folder).glob("*.py"))
    assert files, folder
    wrong = [
        f"{f.relative_to(ROOT)}:{line} imports more.{other}"
        for f in files
        for line, other in imported_folders(f)
        if other in FORBIDDEN[folder]
    ]
    assert not wrong, wrong


def test_the_reader_sees_each_form_of_import(tmp_path: Path) -> None:
    src = tmp_path / "m.py"
    src.write_text(
        "import more.sim.render\nfrom more.real import arm\nfrom more import plan\n"
        "def f():\n    from more.model.train import train\n"
    )
    assert [f for _, f in imported_folders(src)] == ["sim", "real", "plan", "model"]
