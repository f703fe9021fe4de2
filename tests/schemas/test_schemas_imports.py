"""ngm_schemas stays a leaf: pydantic, msgpack, numpy and the standard library only."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import ngm_schemas

PACKAGE_DIR = Path(ngm_schemas.__file__).resolve().parent
ALLOWED_ROOTS = {"pydantic", "pydantic_core", "msgpack", "numpy", "ngm_schemas"}


def test_import_pulls_in_no_torch_or_zenoh() -> None:
    code = (
        "import sys, ngm_schemas, ngm_schemas.jsonschema; "
        "bad = sorted(m for m in sys.modules "
        "if m.split('.')[0] in {'torch', 'zenoh'} or "
        "(m.startswith('ngm_') and not m.startswith('ngm_schemas'))); "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_source_imports_only_allowed_packages() -> None:
    for path in PACKAGE_DIR.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                roots = {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                roots = {node.module.split(".")[0]}
            else:
                continue
            bad = roots - ALLOWED_ROOTS - set(sys.stdlib_module_names)
            assert not bad, f"{path.name} imports {bad}"


def test_all_is_complete() -> None:
    public = {n for n in dir(ngm_schemas) if not n.startswith("_")}
    modules = {
        "admin", "arrays", "camera", "codec", "errors", "ingest", "keys", "messages",
        "pose", "queries", "status", "jsonschema",
    }  # fmt: skip
    assert public - modules == set(ngm_schemas.__all__)
