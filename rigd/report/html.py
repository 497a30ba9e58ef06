"""HTML building blocks for the report: escaped text, tables, collapsible sections, PNGs as
data: URIs, and the page with its inline style. Nothing here loads anything from the
network: the page is one file that opens anywhere, offline."""
from __future__ import annotations

import base64
import html
from pathlib import Path

CSS = """
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: #222; margin: 0 auto;
       max-width: 1240px; padding: 16px 24px 48px; }
h1 { font-size: 22px; margin: 8px 0 4px; } h2 { font-size: 19px; margin: 28px 0 6px; border-bottom: 2px solid #1f5fbf; }
h3 { font-size: 15px; margin: 20px 0 6px; }
p.made, p.caption, p.note { color: #555; } p.caption { font-size: 12.5px; margin: 2px 0 14px; }
table { border-collapse: collapse; margin: 6px 0 12px; font-size: 12.5px; }
th, td { border: 1px solid #d0d4da; padding: 3px 7px; text-align: left; vertical-align: top; }
th { background: #eef1f5; font-weight: 600; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
table.facts th { width: 17em; background: #f6f7f9; font-weight: 500; }
tr.mismatch td { background: #fff4e0; } col.run { border-left: 2px solid #9aa4b2; }
.banner { padding: 8px 12px; border-radius: 4px; margin: 8px 0; background: #e8f5e9; border: 1px solid #a5d6a7; }
.banner.alarm { background: #fff3e0; border-color: #ffb74d; }
.missing { color: #8a5a00; font-style: italic; }
details { margin: 6px 0; } summary { cursor: pointer; font-weight: 600; }
img { max-width: 100%; height: auto; border: 1px solid #e3e6ea; }
section.run { margin-top: 36px; }
"""


def esc(text) -> str:
    return html.escape(str(text), quote=True)


def _attrs(attrs: dict) -> str:
    """class_="x", data_value="1" -> ' class="x" data-value="1"' (None values left out)."""
    return "".join(f' {k.rstrip("_").replace("_", "-")}="{esc(v)}"' for k, v in attrs.items() if v is not None)


def cell(text, tag: str = "td", **attrs) -> str:
    return f"<{tag}{_attrs(attrs)}>{esc(text)}</{tag}>"


def row(cells: list[str], **attrs) -> str:
    return f"<tr{_attrs(attrs)}>{''.join(cells)}</tr>"


def table(head: list[str], body: list[str], colgroups: str = "", **attrs) -> str:
    """`head` and `body` are rows (row()); `colgroups` the <colgroup> markup, if any."""
    return (f"<table{_attrs(attrs)}>{colgroups}<thead>{''.join(head)}</thead>"
            f"<tbody>{''.join(body)}</tbody></table>")


def facts_table(rows, **attrs) -> str:
    """Two (or more) columns: a name, then its value(s)."""
    body = [row([cell(r[0], "th", scope="row")] + [cell(v) for v in r[1:]]) for r in rows]
    return table([], body, class_="facts", **attrs)


def details(summary: str, body: str, open_: bool = False) -> str:
    return f"<details{' open' if open_ else ''}><summary>{esc(summary)}</summary>{body}</details>"


def para(text: str, class_: str | None = None) -> str:
    return f"<p{_attrs({'class_': class_})}>{esc(text)}</p>"


def image(png: Path, alt: str) -> str:
    """A PNG embedded as a data: URI (the page stays one self-contained file)."""
    data = base64.b64encode(Path(png).read_bytes()).decode("ascii")
    return f'<img src="data:image/png;base64,{data}" alt="{esc(alt)}">'


def page(title: str, body: str) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{esc(title)}</title><style>{CSS}</style></head>\n<body>\n{body}\n</body></html>\n")
