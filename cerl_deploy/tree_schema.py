"""The JSON Schema of the tree JSON format, shipped as package data (``schemas/tree.schema.json``).

The schema describes what :class:`cerl_deploy.tree.TreeSpec` accepts, for editors and other
tools; TreeSpec stays the authority (it also refuses duplicate keys and trees deeper than 256
levels, which JSON Schema cannot express).
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

SCHEMA_RESOURCE = "schemas/tree.schema.json"


def tree_schema_text() -> str:
    """The schema file's text, as shipped."""
    return resources.files("cerl_deploy").joinpath(SCHEMA_RESOURCE).read_text(encoding="utf-8")


def tree_schema() -> dict[str, Any]:
    """The schema as a dict (draft 2020-12)."""
    return json.loads(tree_schema_text())
