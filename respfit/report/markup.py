"""The building blocks of respfit's HTML pages: the style sheet, escaping, number
formats, tables and figures. Every piece of text from a study or a result (names of
patients, states, methods, messages) passes through :func:`escape`."""

from __future__ import annotations

import html
import math
import re

__all__ = ["STYLE", "escape", "num", "p_value", "table", "figures_html", "links_html", "slug"]

STYLE = """
body { font-family: sans-serif; margin: 2em auto; max-width: 80em; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; text-align: right; }
th { background: #f2f2f2; } td.t { text-align: left; }
tr.sig td { background: #eef7ee; }
figure { display: inline-block; margin: 0.5em; vertical-align: top; }
figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.8em; max-width: 60em; }
.note { color: #a33; }
"""


def escape(text) -> str:
    return html.escape(str(text), quote=True)


def num(v, digits: int = 3) -> str:
    if v is None or v == "" or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:.{digits}f}"


def p_value(v) -> str:
    if v is None or v == "" or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:.2e}" if v < 1e-3 else f"{v:.4f}"


def table(headers, rows, *, classes=None) -> str:
    """An HTML table; ``rows`` of already formatted cells (strings are escaped here;
    a cell ``("t", text)`` is left-aligned text)."""
    out = ["<table>", "<tr>" + "".join(f"<th>{escape(h)}</th>" for h in headers) + "</tr>"]
    for i, row in enumerate(rows):
        cls = f' class="{escape(classes[i])}"' if classes and classes[i] else ""
        cells = []
        for c in row:
            if isinstance(c, tuple):
                cells.append(f'<td class="t">{escape(c[1])}</td>')
            else:
                cells.append(f"<td>{escape(c)}</td>")
        out.append(f"<tr{cls}>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def figures_html(items) -> str:
    """``[(relative src, caption), ...]`` -> figure elements."""
    return "\n".join(f'<figure><img src="{escape(src)}" alt="{escape(caption)}"><figcaption>{escape(caption)}</figcaption>'
                     "</figure>" for src, caption in items)


def links_html(items) -> str:
    """``[(relative href, text), ...]`` -> a list of links."""
    if not items:
        return ""
    return "<ul>" + "".join(f'<li><a href="{escape(href)}">{escape(text)}</a></li>' for href, text in items) + "</ul>"


def slug(text: str) -> str:
    """``text`` as a safe, readable file name part."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", str(text)).strip("_") or "x"
