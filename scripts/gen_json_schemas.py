"""Regenerate (or, with --check, verify) the JSON Schema files in schemas/json.

Usage: python scripts/gen_json_schemas.py [--check] [DIR]
"""

import sys

from ngm_schemas.jsonschema import main

if __name__ == "__main__":
    sys.exit(main())
