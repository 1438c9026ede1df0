"""A small document model and its two writers: blocks (headings, paragraphs, lists, tables,
figures) rendered to Markdown and to a self-contained HTML page (inline CSS, escaping, PNG
figures as data URIs). Nothing here knows what the report says; that is in
:mod:`stigmarl.analysis.report`.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["Block", "Fig", "Heading", "Items", "Para", "Table", "render_html", "render_markdown"]


@dataclass(frozen=True)
class Heading:
    """A section heading (``level`` 1, 2 or 3)."""

    text: str
    level: int = 2


@dataclass(frozen=True)
class Para:
    """A paragraph; text between backticks is code."""

    text: str


@dataclass(frozen=True)
class Items:
    """A bullet list."""

    items: tuple[str, ...]


@dataclass(frozen=True)
class Table:
    """A table of already formatted cells."""

    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class Fig:
    """A figure: its stem (``figures/<name>.png``), caption and PNG bytes."""

    name: str
    caption: str
    png: bytes


Block = Heading | Para | Items | Table | Fig


def _md_inline(text: str) -> str:
    return text.replace("\n", " ")


def _md_cell(text: str) -> str:
    return _md_inline(text).replace("|", "\\|")


def render_markdown(blocks: Sequence[Block]) -> str:
    """Markdown text of ``blocks``; figures link to ``figures/<name>.png``."""
    parts: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            parts.append(f"{'#' * b.level} {b.text}")
        elif isinstance(b, Para):
            parts.append(_md_inline(b.text))
        elif isinstance(b, Items):
            parts.append("\n".join(f"- {_md_inline(i)}" for i in b.items))
        elif isinstance(b, Table):
            lines = [
                "| " + " | ".join(_md_cell(h) for h in b.headers) + " |",
                "| " + " | ".join("---" for _ in b.headers) + " |",
            ]
            lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in b.rows]
            parts.append("\n".join(lines))
        elif isinstance(b, Fig):
            parts.append(
                f"![{b.caption}](figures/{b.name}.png)\n\n"
                f"*{b.caption}* (SVG: `figures/{b.name}.svg`)"
            )
    return "\n\n".join(parts) + "\n"


def _html_inline(text: str) -> str:
    pieces = text.split("`")
    out = []
    for i, piece in enumerate(pieces):
        esc = html.escape(piece, quote=True)
        if i % 2 == 1:
            out.append(f"<code>{esc}</code>")
        else:
            out.append(esc)
    return "".join(out)


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 2em auto;
       max-width: 72em; padding: 0 1em; color: #1b1b1b; line-height: 1.45; }
h1 { font-size: 1.7em; border-bottom: 2px solid #444; padding-bottom: .2em; }
h2 { font-size: 1.3em; margin-top: 2em; border-bottom: 1px solid #bbb; }
table { border-collapse: collapse; margin: 1em 0; font-size: .9em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: left; vertical-align: top; }
th { background: #f0f0f0; }
tr:nth-child(even) td { background: #fafafa; }
code { font-family: ui-monospace, Menlo, Consolas, monospace; font-size: .92em;
       background: #f3f3f3; padding: 0 .2em; }
figure { margin: 1.5em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { font-size: .9em; color: #444; margin-top: .3em; }
""".strip()


def render_html(blocks: Sequence[Block]) -> str:
    """Self-contained HTML of ``blocks`` (inline CSS, PNG figures as data URIs, no scripts)."""
    title = next((b.text for b in blocks if isinstance(b, Heading)), "report")
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en">',
        "<head>",
        '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(title)}</title>",
        f"<style>\n{_CSS}\n</style>",
        "</head>",
        "<body>",
    ]
    for b in blocks:
        if isinstance(b, Heading):
            parts.append(f"<h{b.level}>{_html_inline(b.text)}</h{b.level}>")
        elif isinstance(b, Para):
            parts.append(f"<p>{_html_inline(b.text)}</p>")
        elif isinstance(b, Items):
            parts.append(
                "<ul>\n" + "\n".join(f"<li>{_html_inline(i)}</li>" for i in b.items) + "\n</ul>"
            )
        elif isinstance(b, Table):
            head = "".join(f"<th>{_html_inline(h)}</th>" for h in b.headers)
            body = "\n".join(
                "<tr>" + "".join(f"<td>{_html_inline(c)}</td>" for c in row) + "</tr>"
                for row in b.rows
            )
            parts.append(
                f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody>\n</table>"
            )
        elif isinstance(b, Fig):
            data = base64.b64encode(b.png).decode("ascii")
            parts.append(
                f'<figure id="{b.name}">\n'
                f'<img src="data:image/png;base64,{data}" alt="{html.escape(b.caption)}">\n'
                f"<figcaption>{_html_inline(b.caption)}</figcaption>\n</figure>"
            )
    parts += ["</body>", "</html>"]
    return "\n".join(parts) + "\n"
