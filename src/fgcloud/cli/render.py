"""Rich tables for command reports (stderr-free: these are the data of a command, on stdout)."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

out = Console(highlight=False)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:,.3f}"
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def render_stats(r: dict) -> None:
    """One file's statistics as two tables: a summary, then classes."""
    t = Table(title=r["file"], show_header=False, title_justify="left")
    t.add_column("key", style="bold")
    t.add_column("value")
    crs = r["crs"]
    crs_text = crs["name"] or f"none ({crs['problem']}; assumed metres)"
    if crs["unit"]:
        crs_text += f" [{crs['unit']}]"
    if crs["epsg"]:
        crs_text += f" EPSG:{crs['epsg']}"
    density = (f"{r['density']:.2f} pt/m² (occupied {r['density_cell_m']:.2f} m cells)"
               if r["density"] is not None else f"n/a ({r['density_note']})")
    rows = [
        ("points", f"{r['points']:,}"),
        ("format", f"{r['format']} {r['version']}, point format {r['point_format']}"),
        ("crs", crs_text),
        ("bounds min", _fmt(r["bounds"]["min"]) if r["bounds"]["min"] else "-"),
        ("bounds max", _fmt(r["bounds"]["max"]) if r["bounds"]["max"] else "-"),
        ("density", density),
        ("returns", ", ".join(f"{k}: {v:,}" for k, v in r["returns"].items()) or "-"),
    ]
    rows += [(f"{name} range", _fmt(v) if v else "-") for name, v in r["ranges"].items()]
    rows += [("extra dims", ", ".join(r["extra_dims"]) or "-"), ("VLRs / EVLRs", f"{r['vlrs']} / {r['evlrs']}"),
             ("duplicates", "-" if r["duplicates"] is None else f"{r['duplicates']:,}")]
    for k, v in rows:
        t.add_row(k, v)
    out.print(t)
    c = Table(title="classes", title_justify="left")
    c.add_column("code", justify="right")
    c.add_column("name")
    c.add_column("points", justify="right")
    c.add_column("share", justify="right")
    for code, n in r["classes"].items():
        c.add_row(code, r["class_names"][code], f"{n:,}", f"{100 * n / max(r['points'], 1):.2f}%")
    out.print(c)


def render_benchmark(result: dict) -> None:
    """A benchmark result as a table: one row per size, seconds and s/10^6 per method, ratios."""
    rows = result["rows"]
    if result["stage"] == "sample":
        t = Table(title=f"benchmark: sample ({result['rounds']} rounds of /{result['factor']})", title_justify="left")
        for col in ("method", "points", "seconds", "s per 1e6", "peak MiB"):
            t.add_column(col, justify="right")
        for r in rows:
            t.add_row(r["method"], f"{r['points']:,}", f"{r['seconds']:.4f}", f"{r['s_per_1e6']:.3f}",
                      f"{r['peak_mb_above_data']:.1f}")
        out.print(t)
        return
    keys = [k for k in rows[0] if k.endswith("_s_per_1e6")] if rows else []
    t = Table(title=f"benchmark: {result['stage']}", title_justify="left")
    t.add_column("points", justify="right")
    for k in keys:
        t.add_column(k.replace("_s_per_1e6", " s/1e6"), justify="right")
    ratio_keys = [k for k in (rows[0] if rows else {}) if k.startswith("speedup")]
    for k in ratio_keys:
        t.add_column(k.replace("_", " "), justify="right")
    for r in rows:
        t.add_row(f"{r['points']:,}", *[f"{r[k]:.3f}" for k in keys], *[f"{r[k]:.2f}x" for k in ratio_keys])
    out.print(t)
