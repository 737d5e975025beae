"""docs/ARCHITECTURE.md names every module of the tree, and names no module that is gone."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "ARCHITECTURE.md"
PACKAGES = ("dbmm_rl", "envs")


def _modules() -> set[str]:
    found = set()
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            rel = path.relative_to(ROOT).as_posix()
            if path.name != "__init__.py" and "/conf/" not in rel:
                found.add(rel)
    return found


def _named(text: str) -> set[str]:
    return set(re.findall(r"`((?:dbmm_rl|envs)/[\w/]+\.py)`", text))


def test_every_module_is_named_in_the_architecture_doc():
    missing = sorted(_modules() - _named(DOC.read_text()))
    assert not missing, f"docs/ARCHITECTURE.md does not name these modules (give each its one job): {missing}"


def _table_rows(text: str) -> str:
    # The module tables; the worked examples elsewhere name files that do not exist yet.
    return "\n".join(line for line in text.splitlines() if line.startswith("| `"))


def test_the_architecture_doc_names_no_missing_module():
    stale = sorted(_named(_table_rows(DOC.read_text())) - _modules())
    assert not stale, f"docs/ARCHITECTURE.md names modules that do not exist: {stale}"


def test_the_checks_see_a_new_module(tmp_path):
    # The walk itself must find modules: a fake one is reported until the doc names it.
    text = DOC.read_text()
    assert "dbmm_rl/model/dbmm.py" in _modules() and "envs/bridge.py" in _modules()
    assert "dbmm_rl/model/new_family.py" not in _named(text)
    assert _named(text + "\n| `dbmm_rl/model/new_family.py` | x |") - _named(text) == {"dbmm_rl/model/new_family.py"}
