"""Generated JSON Schema files: current, valid, and the generator's own behaviour."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ngm_schemas import MESSAGES, SCHEMA_VERSION
from ngm_schemas import jsonschema as js

REPO_JSON_DIR = Path(__file__).resolve().parents[2] / "schemas" / "json"


def test_checked_in_schemas_are_current() -> None:
    assert js.DEFAULT_DIR == REPO_JSON_DIR
    stale = js.check(REPO_JSON_DIR)
    assert stale == [], f"stale JSON schemas {stale}: run python scripts/gen_json_schemas.py"


def test_every_message_has_a_valid_schema() -> None:
    validator = pytest.importorskip("jsonschema").Draft202012Validator
    schemas = js.generate()
    assert set(schemas) == set(MESSAGES)
    for schema in schemas.values():
        validator.check_schema(schema)
        assert schema["x-schema-version"] == SCHEMA_VERSION
        assert schema["properties"]["schema_version"]["default"] == SCHEMA_VERSION


def test_ndarray_schema() -> None:
    schema = js.generate()["SdfRequest"]
    nd = schema["$defs"]["NDArrayMsg"]["properties"]
    assert nd["data"]["type"] == "string"
    assert nd["data"]["format"].startswith("base64")
    spec = schema["properties"]["points"]["x-ndarray"]
    assert spec == {"dtypes": ["<f4"], "shape": ["N", 3], "finite": True, "min_len": 1,
                    "max_len": 4_000_000}  # fmt: skip


def test_write_then_check(tmp_path: Path) -> None:
    assert js.check(tmp_path) == sorted(MESSAGES)
    (tmp_path / "Orphan.json").write_text("{}\n")
    written = js.write(tmp_path)
    assert len(written) == len(MESSAGES)
    assert not (tmp_path / "Orphan.json").exists()
    assert js.check(tmp_path) == []
    text = (tmp_path / "Ack.json").read_text()
    assert text.endswith("}\n")
    assert json.loads(text) == js.generate()["Ack"]
    (tmp_path / "Ack.json").write_text(text.replace("Ack", "Nack"))
    (tmp_path / "Orphan.json").write_text("{}\n")
    assert js.check(tmp_path) == ["Ack", "Orphan"]


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert js.main(["--check", str(tmp_path)]) == 1
    assert js.main([str(tmp_path)]) == 0
    assert js.main(["--check", str(tmp_path)]) == 0
    assert "wrote" in capsys.readouterr().out
