"""The hand-written stub python/ddso/_core.pyi declares everything the extension exports."""

from __future__ import annotations

import ast
from pathlib import Path

import ddso._core as core

STUB = Path(core.__file__).with_name("_core.pyi")


def _declared() -> tuple[set[str], set[str]]:
    tree = ast.parse(STUB.read_text(encoding="utf-8"))
    top = set()
    settings = set()
    for node in tree.body:
        if isinstance(node, (ast.ClassDef, ast.FunctionDef)):
            top.add(node.name)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            top.add(node.target.id)
        if isinstance(node, ast.ClassDef) and node.name == "Settings":
            settings = {n.target.id for n in node.body if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)}
    return top, settings


def test_every_public_name_is_in_the_stub() -> None:
    top, _ = _declared()
    public = {n for n in dir(core) if not n.startswith("_")} | {"__version__"}
    assert public <= top, f"missing in _core.pyi: {sorted(public - top)}"


def test_every_setting_is_in_the_stub() -> None:
    _, settings = _declared()
    fields = set(core.Settings.fields())
    assert fields == settings, f"stub differs: missing {sorted(fields - settings)}, extra {sorted(settings - fields)}"
