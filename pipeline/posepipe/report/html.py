"""Render the report's blocks (headings, text, tables, figures) as Markdown and as one HTML file.

The HTML is self-contained: inline CSS, figures embedded as ``data:image/png;base64`` URIs,
no scripts and no external references, so it opens in a browser with no network.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass

from posepipe.report.tables import Table


@dataclass
class Heading:
    text: str
    level: int = 2


@dataclass
class Text:
    text: str


@dataclass
class Figure:
    name: str  # file name under figures/
    caption: str
    png: bytes


Block = Heading | Text | Table | Figure

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 1200px;
       color: #222; background: #fff; padding: 0 1em; }
h1 { border-bottom: 2px solid #446; padding-bottom: .2em; }
h2 { margin-top: 2em; border-bottom: 1px solid #ccd; }
table { border-collapse: collapse; margin: .6em 0 1.4em; font-size: 13px; }
caption { text-align: left; font-weight: 600; padding: .3em 0; }
th, td { border: 1px solid #ccd; padding: 3px 7px; text-align: right; white-space: nowrap; }
th { background: #eef; }
td:first-child, th:first-child { text-align: left; }
tr:nth-child(even) td { background: #f8f8fc; }
figure { margin: 1em 0 2em; }
figcaption { font-size: 13px; color: #444; }
img { max-width: 100%; border: 1px solid #ddd; }
.note { font-size: 12px; color: #555; }
.count { font-size: 12px; font-weight: normal; color: #333; }
"""


def _md_cell(text: str, bold: bool) -> str:
    text = text.replace("|", "\\|")
    return f"**{text}**" if bold and text != "-" else text


def to_markdown(title: str, blocks: list[Block]) -> str:
    out = [f"# {title}", ""]
    for b in blocks:
        if isinstance(b, Heading):
            out += ["#" * b.level + " " + b.text, ""]
        elif isinstance(b, Text):
            out += [b.text, ""]
        elif isinstance(b, Table):
            out += [f"**{b.title}**" + (f"  \n_{b.count}_" if b.count else ""), ""]
            out.append("| " + " | ".join(_md_cell(h, False) for h in b.header) + " |")
            out.append("|" + "|".join(["---"] + ["---:"] * (len(b.header) - 1)) + "|")
            for row, bold in zip(b.rows, b.bold):
                out.append("| " + " | ".join(_md_cell(c, f) for c, f in zip(row, bold)) + " |")
            out.append("")
            if b.note:
                out += [f"_{b.note}_", ""]
        elif isinstance(b, Figure):
            out += [f"![{b.caption}](figures/{b.name})", "", f"_{b.caption}_", ""]
    return "\n".join(out)


def _html_table(t: Table) -> str:
    count = f'<br><span class="count">{html.escape(t.count)}</span>' if t.count else ""
    parts = [f"<table><caption>{html.escape(t.title)}{count}</caption><thead><tr>"]
    parts += [f"<th>{html.escape(h)}</th>" for h in t.header]
    parts.append("</tr></thead><tbody>")
    for row, bold in zip(t.rows, t.bold):
        cells = "".join(f"<td><b>{html.escape(c)}</b></td>" if f and c != "-" else f"<td>{html.escape(c)}</td>"
                        for c, f in zip(row, bold))
        parts.append(f"<tr>{cells}</tr>")
    parts.append("</tbody></table>")
    if t.note:
        parts.append(f'<p class="note">{html.escape(t.note)}</p>')
    return "".join(parts)


def to_html(title: str, blocks: list[Block]) -> str:
    body = [f"<h1>{html.escape(title)}</h1>"]
    for b in blocks:
        if isinstance(b, Heading):
            level = min(6, max(2, b.level))
            body.append(f"<h{level}>{html.escape(b.text)}</h{level}>")
        elif isinstance(b, Text):
            body.append(f"<p>{html.escape(b.text)}</p>")
        elif isinstance(b, Table):
            body.append(_html_table(b))
        elif isinstance(b, Figure):
            data = base64.b64encode(b.png).decode("ascii")
            body.append(f'<figure><img alt="{html.escape(b.caption)}" src="data:image/png;base64,{data}">'
                        f"<figcaption>{html.escape(b.caption)}</figcaption></figure>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")
