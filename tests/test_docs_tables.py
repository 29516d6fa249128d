"""The tables in docs/driving.md and docs/results.md are those the stored records give.

``python docs/driving_tables.py --write`` prints every table between its BEGIN / END markers
from the records under docs/driving/; a table written while a run was still going, or left
behind when the records changed, differs from what the records give now.
"""

import importlib.util
from pathlib import Path

DOCS = Path(__file__).resolve().parent.parent / "docs"


def _tables_module():
    spec = importlib.util.spec_from_file_location("driving_tables", DOCS / "driving_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_stored_tables_match_the_records():
    tables = _tables_module()
    written = [f"{path.name}:{name}" for path in tables.DOCS for name in tables.SECTIONS
               if f"<!-- BEGIN {name} -->" in path.read_text()]
    assert len(written) >= 10  # the main, criteria, paired, learned, forensic, study and sweep tables
    assert tables.stale() == []
