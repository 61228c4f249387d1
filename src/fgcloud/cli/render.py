"""Rich tables for command reports (stderr-free: these are the data of a command, on stdout)."""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.padding import Padding
from rich.table import Table

# no markup: the text is data (a file's CRS unit "[metre]", a hint "pip install 'fgcloud[open3d]'"), which
# rich would otherwise read as style tags and drop
out = Console(highlight=False, markup=False)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:,.3f}"
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def _range(name: str, v) -> str:
    """A dimension's min, max: integers as integers (intensity, colours), and colours that are all zero said so."""
    if not v:
        return "-"
    if all(float(x).is_integer() for x in v):
        if name in ("red", "green", "blue", "nir") and not any(v):
            return "0 (all zero: no colour recorded)"
        return ", ".join(f"{int(x):,}" for x in v)
    return _fmt(v)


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
    density = (f"{r['density']:.3g} pt/m² of the occupied area"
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
    rows += [(f"{name} range", _range(name, v)) for name, v in r["ranges"].items()]
    rows += [("extra dims", ", ".join(r["extra_dims"]) or "-"), ("VLRs / EVLRs", f"{r['vlrs']} / {r['evlrs']}"),
             ("duplicates", "-" if r["duplicates"] is None else f"{r['duplicates']:,}")]
    rows += _provenance_rows(r)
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


def _provenance_rows(r: dict) -> list[tuple[str, str]]:
    """Who wrote the file: its generating software, and fgcloud's provenance VLR when it has one."""
    rows = [("written by", r.get("generating_software") or "-")]
    rec = r.get("provenance")
    if rec:
        model = f"; model {rec['model']} (sha256 {rec.get('weights_sha256', '?')[:12]})" if rec.get("model") else ""
        rows.append(("fgcloud", f"{rec.get('version', '?')}: {rec.get('command') or 'command not recorded'}{model}"))
        for step in rec.get("history") or []:
            rows.append(("  earlier", f"{step.get('version', '?')}: {step.get('command') or '-'}"
                         + (f"; model {step['model']}" if step.get("model") else "")))
    return rows


def _print_peer(result: dict) -> None:
    peer = result.get("peer")
    if peer and peer["status"] != "timed":
        out.print(f"peer {peer['name']}: {peer['status']} ({peer['reason']})")


def render_benchmark(result: dict) -> None:
    """A benchmark result as a table: one row per size, seconds and s/10^6 per method, ratios."""
    rows = result["rows"]
    _print_peer(result)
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


def render_scores(res: dict) -> None:
    """OA, mIoU, per-class table and the confusion matrix."""
    out.print(f"OA {res['oa']:.4f}   mIoU {res['miou']:.4f}   ({res['points']:,} labelled points)")
    t = Table(title="per class", title_justify="left")
    for col in ("class", "IoU", "precision", "recall", "points"):
        t.add_column(col, justify="right")
    for name, r in res["per_class"].items():
        f = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
        t.add_row(name, f(r["iou"]), f(r["precision"]), f(r["recall"]), f"{r['points']:,}")
    out.print(t)
    c = Table(title="confusion (rows: truth, columns: prediction)", title_justify="left")
    c.add_column("")
    for name in res["classes"]:
        c.add_column(name, justify="right")
    for name, row in zip(res["classes"], res["confusion"], strict=True):
        c.add_row(name, *[f"{v:,}" for v in row])
    out.print(c)
    if len(res.get("files", [])) > 1:
        # a line per file, not a table: a column per class made the table wider than a terminal (each cell cut
        # to "0.8…" at 80 columns), and a file's name cannot wrap in a cell; the JSON has the full paths
        out.print("per file (mIoU over the classes each file has)")
        f = lambda v: "-" if v is None or v != v else f"{v:.3f}"  # noqa: E731
        for r in res["files"]:
            ious = ", ".join(f"{n} {f(r['per_class'][n]['iou'])}" for n in res["classes"]
                             if r["per_class"][n]["iou"] is not None)
            out.print(Padding(f"{Path(r['file']).name}: {r['points']:,} points ({r['source']} codes), "
                              f"{r['density']:.1f} pt/m², OA {f(r['oa'])}, mIoU {f(r['miou'])}", (0, 0, 0, 2), expand=False))
            out.print(Padding(f"IoU {ious or '-'}", (0, 0, 0, 4), expand=False))


def plot_confusion(res: dict) -> bytes:
    """The confusion matrix, row-normalised, as a PNG (the command commits it like any output)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cm = np.asarray(res["confusion"], dtype=float)
    norm = cm / np.maximum(cm.sum(axis=1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(5, 4.4))
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(res["classes"])), res["classes"], rotation=45, ha="right")
    ax.set_yticks(range(len(res["classes"])), res["classes"])
    for i in range(len(cm)):
        for j in range(len(cm)):
            ax.text(j, i, f"{int(cm[i, j]):,}", ha="center", va="center", fontsize=7,
                    color="white" if norm[i, j] > 0.5 else "black")
    ax.set(xlabel="prediction", ylabel="truth", title=f"OA {res['oa']:.3f}  mIoU {res['miou']:.3f}")
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=120)
    plt.close(fig)
    return png.getvalue()


def render_pipeline(result: dict) -> None:
    t = Table(title=(f"benchmark: {result['points']:,} points, {result['device']} ({result['device_name']}), "
                     f"{result['threads']} threads, tiles of {result['tile_points']:,}"), title_justify="left")
    for col in ("stage", "seconds", "s per 1e5 points", "points/s"):
        t.add_column(col, justify="right")
    for k, v in result["seconds"].items():
        t.add_row(k, f"{v:.3f}", f"{result['seconds_per_1e5'][k]:.4f}", f"{result['points_per_s'][k]:,.0f}")
    out.print(t)
    if "filter_speedup_vs_open3d" in result:
        out.print(f"filter: {result['filter_speedup_vs_open3d']:.2f}x faster than Open3D on the same points")
    _print_peer(result)
    if "command" in result:
        cmd = result["command"]
        t = Table(title=f"total: {cmd['command']}, by its own stages", title_justify="left")
        for col in ("stage", "seconds", "share"):
            t.add_column(col, justify="right")
        for k, v in [*cmd["stages_s"].items(), ("other (start, imports, checks)", cmd["other_s"]),
                     ("total", cmd["total_s"])]:
            name = f"  {k} (in segment)" if k in cmd["within_segment"] else k
            t.add_row(name, f"{v:.3f}", f"{100 * v / cmd['total_s']:.1f}%" if cmd["total_s"] else "-")
        out.print(t)
    if "total_check" in result:
        out.print(result["total_check"]["note"])
    out.print(f"peak RSS {result['peak_rss_mb']:.0f} MiB")


def render_protocol(score: dict) -> None:
    """A benchmark protocol's headline numbers and per-class IoU (``evaluation.protocols.score``)."""
    f = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
    metrics = "   ".join(f"{k} {f(score[k])}" for k in ("miou", "oa", "macc") if k in score)
    out.print(f"protocol {score['protocol']} ({score['split']}): {metrics}   ({score['points']:,} scored points)")
    t = Table(title=f"per class ({score['dataset']})", title_justify="left")
    t.add_column("class", justify="right")
    t.add_column("IoU", justify="right")
    for name, iou in score["per_class"].items():
        t.add_row(name, f(iou))
    out.print(t)
    if score["missing"]:
        out.print(f"not in these files, so not in the mean: {', '.join(score['missing'])}; the mean is not the "
                  "benchmark's number")
