"""Every file and image linked from the documentation exists (issue 17: docs must not reference
missing files).

Markdown links ``[text](target)``, images ``![alt](target)`` and HTML ``src=``/``href=`` in
README.md and every ``docs/**/*.md`` are resolved against the linking file's folder; URLs
(``scheme:``) and in-page anchors (``#...``) are not files and are left out.
"""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
# [text](target "title") and ![alt](target); target without spaces or in <...>
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*(<[^>]*>|[^)\s]+)(?:\s+\"[^\"]*\")?\s*\)")
HTML = re.compile(r"""\b(?:src|href)\s*=\s*["']([^"']+)["']""", re.IGNORECASE)
FENCE = re.compile(r"^(```|~~~)")


def _prose(text: str) -> str:
    """The text outside fenced code blocks and inline code spans."""
    out, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line.lstrip()):
            fenced = not fenced
            continue
        if not fenced:
            out.append(re.sub(r"`[^`]*`", "", line))
    return "\n".join(out)


def links(md: Path) -> list[str]:
    """Relative file targets linked from ``md`` (anchors and queries dropped)."""
    text = _prose(md.read_text(encoding="utf-8"))
    found = [m.group(1).strip("<>") for m in LINK.finditer(text)]
    found += HTML.findall(text)
    out = []
    for target in found:
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("#"):
            continue  # URL (http:, mailto:, ...) or in-page anchor
        path = unquote(target.split("#", 1)[0].split("?", 1)[0])
        if path:
            out.append(path)
    return out


def test_the_link_parser_finds_links_and_images(tmp_path):
    md = tmp_path / "a.md"
    md.write_text("see [b](b.md#x), ![pic](img/p.png \"t\"), <img src=\"h.png\">, "
                  "[web](https://example.org/x.png), [here](#top), `[code](c.png)`\n"
                  "```\n![fenced](f.png)\n```\n[<sp>](<with space.md>)\n", encoding="utf-8")
    assert links(md) == ["b.md", "img/p.png", "with space.md", "h.png"]


@pytest.mark.parametrize("md", DOCS, ids=[str(p.relative_to(ROOT)) for p in DOCS])
def test_every_linked_file_exists(md):
    missing = [t for t in links(md) if not (md.parent / t).exists()]
    assert not missing, f"{md.relative_to(ROOT)} links to missing files: {missing}"
