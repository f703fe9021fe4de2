"""JSON Schema of every top-level message, kept in ``schemas/json`` so wire diffs show in review.

Usage: ``python -m ngm_schemas.jsonschema [--check] [DIR]``. Without ``--check`` it (re)writes
``DIR/<MessageName>.json``; with it, it exits 1 and lists the stale files.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ._base import SCHEMA_VERSION
from .messages import MESSAGES

__all__ = ["DEFAULT_DIR", "check", "generate", "main", "render", "write"]

DEFAULT_DIR = Path(__file__).resolve().parents[1] / "json"
"""``schemas/json`` of the source tree this package was imported from."""

_DIALECT = "https://json-schema.org/draft/2020-12/schema"


def generate() -> dict[str, dict[str, Any]]:
    """Build the JSON Schema (validation mode) of every top-level message.

    Returns:
        Schemas by message name.
    """
    out: dict[str, dict[str, Any]] = {}
    for name, cls in MESSAGES.items():
        schema = cls.model_json_schema(mode="validation")
        schema["$schema"] = _DIALECT
        schema["x-schema-version"] = SCHEMA_VERSION
        out[name] = schema
    return out


def render(schema: dict[str, Any]) -> str:
    """Format one schema as file text: sorted keys, indent 2, trailing newline.

    Args:
        schema: A JSON Schema.

    Returns:
        The file contents.
    """
    return json.dumps(schema, sort_keys=True, indent=2, ensure_ascii=False) + "\n"


def write(directory: Path | str = DEFAULT_DIR) -> list[Path]:
    """Write ``<MessageName>.json`` for every message and delete schema files of no message.

    Args:
        directory: Target folder, created if needed.

    Returns:
        The files written.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    schemas = generate()
    for old in directory.glob("*.json"):
        if old.stem not in schemas:
            old.unlink()
    written = []
    for name, schema in schemas.items():
        path = directory / f"{name}.json"
        path.write_text(render(schema), encoding="utf-8")
        written.append(path)
    return written


def check(directory: Path | str = DEFAULT_DIR) -> list[str]:
    """List the schema files in ``directory`` that are missing, outdated or orphaned.

    Args:
        directory: Folder holding the generated files.

    Returns:
        Sorted names of stale messages (empty when everything is current).
    """
    directory = Path(directory)
    schemas = generate()
    stale = {
        name
        for name, schema in schemas.items()
        if not (directory / f"{name}.json").is_file()
        or (directory / f"{name}.json").read_text(encoding="utf-8") != render(schema)
    }
    stale.update(p.stem for p in directory.glob("*.json") if p.stem not in schemas)
    return sorted(stale)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point.

    Args:
        argv: Arguments (default ``sys.argv[1:]``).

    Returns:
        Exit status: 0, or 1 when ``--check`` finds stale files.
    """
    parser = argparse.ArgumentParser(prog="python -m ngm_schemas.jsonschema", description=__doc__)
    parser.add_argument("--check", action="store_true", help="only report stale files")
    parser.add_argument("directory", nargs="?", type=Path, default=DEFAULT_DIR)
    args = parser.parse_args(argv)
    if args.check:
        stale = check(args.directory)
        for name in stale:
            print(f"stale: {args.directory / (name + '.json')}")
        if stale:
            print("run: python scripts/gen_json_schemas.py", file=sys.stderr)
        return 1 if stale else 0
    written = write(args.directory)
    print(f"wrote {len(written)} schemas to {args.directory}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
