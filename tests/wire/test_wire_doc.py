"""docs/wire.md lists every key of shared.wire.keys.Keys and every message kind of KINDS."""

import re

from shared.wire.codec import KINDS
from shared.wire.keys import Keys
from tests.helpers_proc import ROOT


def _table_rows() -> list[list[str]]:
    text = (ROOT / "docs" / "wire.md").read_text()
    section = text.split("## Keys", 1)[1].split("\n## ", 1)[0]
    return [[c.strip() for c in line.strip().strip("|").split("|")] for line in section.splitlines()
            if line.startswith("|") and not line.startswith("|---")]


def test_every_key_is_in_the_table():
    rows = {r[0]: r for r in _table_rows()}
    for attr, rel in Keys.RELATIVE.items():
        assert attr in rows, f"docs/wire.md: no row for Keys.{attr}"
        assert rows[attr][1].replace("\\", "") == rel, f"docs/wire.md: {attr} is {rel!r}, table says {rows[attr][1]!r}"


def test_every_kind_is_named_in_the_table():
    table = " ".join(" ".join(r) for r in _table_rows())
    named = set(re.findall(r"[a-z_]+(?:\.[a-z_]+)?", table))
    missing = [k for k in KINDS if k not in named and k not in ("reply", "error")]
    assert not missing, f"docs/wire.md: kinds missing from the key table: {missing}"
