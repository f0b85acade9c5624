import os
from pathlib import Path

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("RERUN_ANALYTICS", "false")

ROOT = Path(__file__).resolve().parents[1]
TREES = ROOT / "examples" / "trees"
TREE_FILES = sorted(TREES.glob("*.json"))


@pytest.fixture
def write_tree(tmp_path):
    """Write JSON text (or a dict) to a file and return its path."""
    import json

    def write(content, name="tree.json"):
        path = tmp_path / name
        path.write_text(content if isinstance(content, str) else json.dumps(content))
        return path

    return write
