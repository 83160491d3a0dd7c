"""docs/reference/wire.md lists every key of shared.wire.keys.Keys and every message kind of KINDS."""

import re

from shared.wire.codec import KINDS
from shared.wire.keys import Keys
from tests.helpers_proc import ROOT

DOC = "docs/reference/wire.md"


def _table_rows() -> list[list[str]]:
    text = (ROOT / DOC).read_text()
    section = text.split("## Keys", 1)[1].split("\n## ", 1)[0]
    return [[c.strip() for c in line.strip().strip("|").split("|")] for line in section.splitlines()
            if line.startswith("|") and not line.startswith("|---")]


def test_every_key_is_in_the_table():
    rows = {r[0]: r for r in _table_rows()}
    for attr, rel in Keys.RELATIVE.items():
        assert attr in rows, f"{DOC}: no row for Keys.{attr}"
        assert rows[attr][1].replace("\\", "") == rel, f"{DOC}: {attr} is {rel!r}, table says {rows[attr][1]!r}"


def test_every_kind_is_named_in_the_table():
    table = " ".join(" ".join(r) for r in _table_rows())
    named = set(re.findall(r"[a-z_]+(?:\.[a-z_]+)?", table))
    missing = [k for k in KINDS if k not in named and k not in ("reply", "error")]
    assert not missing, f"{DOC}: kinds missing from the key table: {missing}"


def test_graph_keys_match_the_table(tmp_path):
    """deploy/graph.toml's pubs/subs/queryables/gets are keys of the table, and every key the
    table says is published (or a queryable) has a publisher (or a queryable) in the graph."""
    from deploy.graph import load_graph

    rows = {r[1].replace("\\", ""): r for r in _table_rows()}
    graph = load_graph(ROOT / "deploy" / "graph.toml", tmp_path)
    by_role: dict[str, set[str]] = {}
    for s in graph.services:
        for role, keys in s.keys.items():
            for k in keys:
                assert k in rows, f"deploy/graph.toml: {s.name} {role} {k!r}: not in the {DOC} key table"
                by_role.setdefault(role, set()).add(k)
    for key, row in rows.items():
        who = row[2]
        if "publishes" in who:
            assert key in by_role.get("pubs", set()), f"{DOC}: {key} is published, graph.toml has no pubs"
        if "queryable" in who and "subscribers" not in who:
            assert key in by_role.get("queryables", set()), f"{DOC}: {key} is a queryable; graph.toml has none"
