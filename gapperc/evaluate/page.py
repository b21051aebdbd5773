"""Pieces of the self-contained report pages (``gapperc evaluate``, ``gapperc noise-report``)."""
from __future__ import annotations

import base64
import html

from gapperc.render import figure_png


def png_img(fig, dpi: int = 90) -> str:
    """The matplotlib figure as an embedded ``<img>`` (a PNG in a data URI)."""
    return f'<img alt="figure" src="data:image/png;base64,{base64.b64encode(figure_png(fig, dpi=dpi)).decode()}">'


def html_table(head: list, rows: list[list]) -> str:
    """A table with header ``head`` and ``rows``, every cell escaped."""
    th = "".join(f"<th>{html.escape(str(h))}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"
