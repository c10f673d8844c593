"""The report's HTML helpers: escaping, tables, images, the manifest summary."""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

import polars as pl

from ...data.manifest import stage_label
from .figures import png_size  # noqa: E402
from .tables import OUTCOMES  # noqa: E402

# ----------------------------------------------------------------------------- HTML

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;
 max-width:1180px;margin:0 auto;padding:1.2rem 1.6rem 3rem;color:#222;line-height:1.45;
 background:#fff}
h1{font-size:1.65rem;margin:.2rem 0 .4rem}
h2{font-size:1.3rem;border-bottom:2px solid #ddd;padding-bottom:.2rem;margin-top:2.2rem}
h3{font-size:1.05rem;margin:1.4rem 0 .3rem}
p.lead{color:#555;margin-top:0}
nav{margin:.6rem 0 1rem;font-size:.95rem}nav a{margin-right:.9rem}
table{border-collapse:collapse;font-size:.86rem;margin:.5rem 0 1.2rem}
caption{text-align:left;font-size:.85rem;color:#555;padding-bottom:.25rem}
th,td{border:1px solid #d0d0d0;padding:.22rem .55rem}
th{background:#f2f2f2;font-weight:600}
td.num{text-align:right;font-variant-numeric:tabular-nums}
tbody tr:nth-child(even){background:#fafafa}
figure{margin:.6rem 0 1rem}
figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.84rem;color:#555;margin-top:.2rem}
.row{display:flex;flex-wrap:wrap;gap:1rem;align-items:flex-start}
.row figure{flex:1 1 420px;margin:.4rem 0}
.note{background:#fff8e1;border-left:4px solid #f0b400;padding:.4rem .8rem}
dl.meta{display:grid;grid-template-columns:max-content 1fr;gap:.1rem 1.2rem;font-size:.88rem}
dl.meta dt{font-weight:600}dl.meta dd{margin:0;font-family:ui-monospace,monospace}
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def fmt_rate(r: float | None) -> str:
    """A rate as shown in the tables: percent with one decimal, a dash for none."""
    return "–" if r is None or r != r else f"{100 * r:.1f}%"


def fmt_seconds(s: float) -> str:
    """A duration, to 0.1 s."""
    return f"{s:,.1f} s"


def fmt_number(x: float) -> str:
    """Any other measured number: three decimals (three significant digits below 0.001)."""
    return f"{x:.3f}" if x == 0 or abs(x) >= 1e-3 else f"{x:.3g}"


def fmt_value(key: str, v: Any) -> str:
    """A manifest value as the report shows it: durations (``timings.*``, ``*_s``) to 0.1 s,
    byte counts in MiB to 0.1, whole numbers as they are, other numbers by :func:`fmt_number`;
    text as it is."""
    if v is None or isinstance(v, (bool, str)):
        return str(v)
    leaf = key.rsplit(".", 1)[-1]
    if key.startswith("timings.") or leaf.endswith(("_s", "seconds")):
        return fmt_seconds(v)
    if leaf.endswith("bytes"):
        return f"{v / 2**20:,.1f} MiB"
    return str(v) if isinstance(v, int) else fmt_number(v)


def _table(
    headers: list[str], rows: list[list[tuple[str, bool]]], table_id: str, caption: str
) -> str:
    """An HTML table; each cell is (text, numeric)."""
    head = "".join(f"<th>{_e(h)}</th>" for h in headers)
    body = "".join(
        "<tr>"
        + "".join(f'<td class="num">{_e(c)}</td>' if num else f"<td>{_e(c)}</td>" for c, num in r)
        + "</tr>"
        for r in rows
    )
    return (
        f'<table id="{_e(table_id)}"><caption>{_e(caption)}</caption>'
        f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    )


def _outcome_html(t: pl.DataFrame, table_id: str, caption: str) -> str:
    headers = ["policy", "split", *OUTCOMES, "episodes", "agents"]
    rows = [
        [(r["policy"], False), (r["split"], False)]
        + [(fmt_rate(r[o]), True) for o in OUTCOMES]
        + [(str(r["episodes"]), True), (str(r["agents"]), True)]
        for r in t.iter_rows(named=True)
    ]
    if not rows:
        return '<p class="note">No agents with an outcome.</p>'
    return _table(headers, rows, table_id, caption)


def _img(name: str, alt: str, caption: str, out: Path) -> str:
    w, h = png_size(out / name)
    return (
        f'<figure><img src="{_e(name)}" alt="{_e(alt)}" width="{w}" height="{h}" '
        f'loading="eager"><figcaption>{caption}</figcaption></figure>'
    )


def _manifest_html(root: Path) -> str:
    """What the manifest says of the dataset, as labelled facts: the spec, the package that
    built it, the counts, the files and the time each build stage took."""
    path = root / "manifest.json"
    if not path.is_file():
        return ""
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as err:
        return f'<p class="note">manifest.json could not be read: {_e(err)}</p>'
    if not isinstance(m, dict):
        return ""

    def part(key: str) -> dict:
        v = m.get(key)
        return v if isinstance(v, dict) else {}

    spec, counts, totals, extra = part("spec"), part("counts"), part("totals"), part("extra")
    facts: list[tuple[str, str]] = []
    if m.get("spec_hash") is not None:
        facts.append(("spec", f"{spec.get('name', '?')}, hash {m['spec_hash']}"))
    if m.get("created_by") is not None:
        facts.append(("built by", f"{m['created_by']}, schema version {m.get('schema_version')}"))
    for key, label in (("episodes", "episodes"), ("agent_steps", "agent-steps")):
        if isinstance(counts.get(key), int):
            facts.append((label, f"{counts[key]:,}"))
    if isinstance(totals.get("files"), int):
        size = fmt_value("bytes", totals["bytes"]) if "bytes" in totals else "?"
        facts.append(("files", f"{totals['files']:,}, {size} in all"))
    if extra.get("executor") is not None:
        workers = f", {extra['workers']} rollout workers" if extra.get("workers") else ""
        facts.append(("executor", f"{extra['executor']}{workers}"))
    for key, v in part("timings").items():
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            facts.append((f"time: {stage_label(key)}", fmt_seconds(v)))
    dl = "".join(f"<dt>{_e(k)}</dt><dd>{_e(v)}</dd>" for k, v in facts)
    return f'<h3>About this dataset</h3><dl class="meta">{dl}</dl>' if dl else ""
