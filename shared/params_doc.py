"""docs/reference/params.md, generated from `shared.params.PARAM_SPECS` (the one list of parameters).

    python -m shared.params_doc > docs/reference/params.md

tests/test_docs.py checks that the committed file equals `params_markdown()`, so a parameter added
to PARAM_SPECS without regenerating the reference fails the suite.
"""

from __future__ import annotations

from typing import Any

from shared.params import PARAM_SPECS, ParamSpec

HEADER = """# Parameters (generated)

Generated from `shared.params.PARAM_SPECS` by `python -m shared.params_doc > docs/reference/params.md`;
do not edit by hand (tests/test_docs.py checks it). Every service, the gateway's validation
(`PUT /params`), `--set name=value` and the benchmarks read the same list; `Params` is frozen and
validated against these bounds and choices.

| name | type | default | range or choices | unit | meaning |
|---|---|---|---|---|---|
"""


def _cell(v: Any) -> str:
    return str(v).replace("|", "\\|")


def _range(s: ParamSpec) -> str:
    if s.choices is not None:
        return ", ".join(f"`{c}`" for c in s.choices)
    if s.lo is None and s.hi is None:
        return ""
    lo = "" if s.lo is None else f"{s.lo:g}"
    hi = "" if s.hi is None else f"{s.hi:g}"
    return f"[{lo}, {hi}]"


def params_markdown() -> str:
    """The markdown reference of every parameter: name, type, default, bounds or choices, unit, doc."""
    rows = [f"| `{s.name}` | {s.kind.__name__} | `{_cell(s.default)}` | {_range(s)} | {_cell(s.unit)} "
            f"| {_cell(s.doc)} |\n" for s in PARAM_SPECS]
    return HEADER + "".join(rows)


if __name__ == "__main__":
    print(params_markdown(), end="")
