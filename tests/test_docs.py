"""The docs hold together: every relative markdown link in README.md, CONTRIBUTING.md,
deploy/README.md and docs/**/*.md resolves to a file of the checkout (and a `#anchor` to a
heading of the file it names), and docs/reference/params.md is what `shared.params_doc`
generates from PARAM_SPECS."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from shared.params_doc import params_markdown

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "CONTRIBUTING.md", ROOT / "deploy" / "README.md",
        *sorted((ROOT / "docs").rglob("*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^()\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)


def links(path: Path) -> list[str]:
    text = FENCE.sub("", path.read_text())
    text = re.sub(r"`[^`\n]*`", "", text)  # inline code is not a link
    return [m.group(1) for m in LINK.finditer(text)]


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    h = re.sub(r"[`*_]", "", heading.strip().lower())
    h = re.sub(r"[^\w\- ]", "", h)
    return h.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = FENCE.sub("", path.read_text())
    return {slug(m.group(1)) for m in re.finditer(r"^#{1,6}\s+(.*)$", text, flags=re.M)}


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(doc: Path) -> None:
    bad = []
    for target in links(doc):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        dest = (doc.parent / file_part).resolve() if file_part else doc
        if not dest.exists():
            bad.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            bad.append(f"{target} (no such heading)")
    assert not bad, f"{doc.relative_to(ROOT)}: links that resolve to nothing: {bad}"


def test_params_reference_is_generated_from_param_specs() -> None:
    committed = (ROOT / "docs" / "reference" / "params.md").read_text()
    assert committed == params_markdown(), (
        "docs/reference/params.md differs from PARAM_SPECS: python -m shared.params_doc > docs/reference/params.md")


def test_no_plots_in_docs() -> None:
    """Plots are regenerated (python -m benchmarks.plots), not kept: only the README's images stay."""
    pngs = [p.relative_to(ROOT) for p in (ROOT / "docs").rglob("*.png") if "plots" not in p.parts]
    assert all(p.parts[:2] == ("docs", "img") for p in pngs), pngs
