"""HTML pieces for the report: every text escaped, every image inlined as a data: URI (the page is
one file: no links, scripts, fonts or images outside it)."""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;margin:1.5em auto;max-width:1250px;
padding:0 1em;color:#222;line-height:1.4}
h1{font-size:1.6em}h2{border-bottom:2px solid #ccc;padding-top:.6em;margin-top:1.6em}
h3{margin-bottom:.3em}
table{border-collapse:collapse;margin:.5em 0 1em;font-size:.88em}
th,td{border:1px solid #bbb;padding:.2em .5em;text-align:right;vertical-align:top}
th{background:#eee}td.l,th.l{text-align:left}
tr.paper td{background:#f3f3ff;font-style:italic}
.bad{background:#f8d0d0}.good{background:#d8f0d8}.err{color:#a00;white-space:pre-wrap}
.note{color:#555;font-size:.9em}.quick{background:#fff3c4;padding:.6em;border:1px solid #e0c060}
img{max-width:100%;height:auto;border:1px solid #ddd}
.grid{display:flex;flex-wrap:wrap;gap:.6em}.grid figure{margin:0;max-width:420px}
figcaption{font-size:.8em;color:#444}
pre{background:#f6f6f6;padding:.5em;overflow:auto;font-size:.8em;max-height:30em}
nav a{margin-right:.8em}.scroll{overflow-x:auto}
"""


def esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def fmt(x: Any) -> str:
    """A figure as metrics.json holds it (so the page shows the run's own number); None: —."""
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return repr(x) if abs(x) < 1e6 else f"{x:.4g}"
    if isinstance(x, list):
        return "[" + ", ".join(fmt(v) for v in x) + "]"
    return str(x)


def cell(x: Any, cls: str = "") -> str:
    c = f' class="{cls}"' if cls else ""
    return f"<td{c}>{esc(fmt(x))}</td>"


def table(header: Sequence[str], rows: Iterable[Sequence[Any]], *, left: int = 1,
          row_classes: Sequence[str] | None = None) -> str:
    """A table; the first `left` columns are text (left-aligned). A cell may be given as a
    (value, css class) pair, or as raw HTML wrapped in Raw."""
    out = ['<div class="scroll"><table><tr>']
    out += [f'<th{" class=l" if i < left else ""}>{esc(h)}</th>' for i, h in enumerate(header)]
    out.append("</tr>")
    for k, row in enumerate(rows):
        rc = row_classes[k] if row_classes and row_classes[k] else ""
        out.append(f'<tr class="{rc}">' if rc else "<tr>")
        for i, v in enumerate(row):
            cls = "l" if i < left else ""
            if isinstance(v, Raw):
                out.append(f'<td class="{cls}">{v.text}</td>' if cls else f"<td>{v.text}</td>")
            elif isinstance(v, tuple):
                out.append(cell(v[0], (cls + " " + v[1]).strip()))
            else:
                out.append(cell(v, cls))
        out.append("</tr>")
    out.append("</table></div>")
    return "".join(out)


class Raw:
    """HTML already made (and escaped) by this module."""

    def __init__(self, text: str) -> None:
        self.text = text


def png_uri(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def img(data: bytes, alt: str) -> str:
    return f'<img src="{png_uri(data)}" alt="{esc(alt)}">'


def img_file(path: Path, alt: str) -> str:
    try:
        return img(path.read_bytes(), alt)
    except OSError:
        return f'<p class="err">{esc(path.name)}: not written</p>'


def figure(inner: str, caption: str) -> str:
    return f"<figure>{inner}<figcaption>{esc(caption)}</figcaption></figure>"


def json_block(obj: Any) -> str:
    return f"<pre>{esc(json.dumps(obj, indent=1))}</pre>"


def section(anchor: str, title: str, body: str) -> str:
    return f'<section id="{esc(anchor)}"><h2>{esc(title)}</h2>{body}</section>'


def page(title: str, nav: Sequence[tuple[str, str]], body: str) -> str:
    links = "".join(f'<a href="#{esc(a)}">{esc(t)}</a>' for a, t in nav)
    return (
        "<!DOCTYPE html>\n<html lang=en><head><meta charset=utf-8>"
        f"<title>{esc(title)}</title><style>{CSS}</style></head><body>"
        f"<h1>{esc(title)}</h1><nav>{links}</nav>{body}</body></html>\n"
    )
