"""``report.html`` of an ablation: one self-contained file that opens without network access.

Sections: the table (Table-2 shape, marks as in table.md), the funnel (which stage loses the
queries: a table, a bar chart and one sentence per run), error CDFs (translation and
rotation, one curve per run), the reliability of the fixes' confidence (bins of confidence
against the share within (2 m, 5°), with the expected calibration error), a map of ground truth / prior / estimate positions over the
roads and the sampled map views, and match images (query | render with the PnP inliers) of
the best and worst queries of the headline run (the best non-oracle row).

Every image is a PNG or JPEG embedded as a ``data:`` URI and the CSS is inline: the file
references nothing outside itself. Plots use matplotlib's object API on an Agg canvas (no
pyplot state).
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections import Counter
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from meshloc.localization.confidence import TARGET as CONFIDENCE_TARGET
from meshloc.util.files import write_text_atomic

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from meshloc.evaluation.ablation.results import AblationResult, RunOutcome

FUNNEL_D = (10, 25)

COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22",
          "#17becf")
N_MATCH_IMAGES = 2  # best and worst queries shown each

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 24px auto; max-width: 1220px;
       color: #1d1d1f; background: #fff; line-height: 1.4; }
h1 { font-size: 26px; margin-bottom: 4px; } h2 { font-size: 20px; margin-top: 34px; border-bottom: 1px solid #ddd; }
.meta { color: #555; font-size: 13px; }
table { border-collapse: collapse; font-size: 13px; margin: 10px 0; }
th, td { border: 1px solid #d0d0d0; padding: 4px 8px; }
th { background: #f2f4f7; } td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
tr.oracle td { background: #fafafa; color: #555; }
.caption { font-size: 12px; color: #555; max-width: 1100px; }
figure { margin: 12px 0; } figcaption { font-size: 12px; color: #555; }
img { max-width: 100%; border: 1px solid #e0e0e0; }
.grid2 { display: grid; grid-template-columns: 1fr 1fr; gap: 14px; }
.sentence { font-size: 14px; margin: 4px 0; } code { font-size: 12px; background: #f4f4f4; padding: 1px 4px; }
pre { background: #f6f8fa; padding: 10px; font-size: 12px; overflow-x: auto; }
"""


# ---------------------------------------------------------------------------- helpers
def _new_figure(w: float, h: float) -> "Figure":
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def figure_png(fig: "Figure") -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return buf.getvalue()


def data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _img(data: bytes, mime: str, alt: str) -> str:
    return f'<img src="{data_uri(data, mime)}" alt="{html.escape(alt)}">'


def _e(x: Any) -> str:
    return html.escape(str(x))


def _label(o: "RunOutcome") -> str:
    return f"{o.spec.init} + {o.spec.matcher}"


# ---------------------------------------------------------------------------- figures
def cdf_figure(runs: Sequence["RunOutcome"], thresholds: Sequence[Sequence[float]]) -> "Figure":
    """Share of all queries with an error <= x (translation, rotation); a no_fix never arrives."""
    fig = _new_figure(11, 4)
    axes = fig.subplots(1, 2)
    for k, (ax, attr, unit, lo, hi) in enumerate(((axes[0], "t_m", "m", 0.01, 100.0),
                                                   (axes[1], "r_deg", "°", 0.01, 180.0))):
        for i, o in enumerate(runs):
            errs = np.array([getattr(e, attr) for e in o.metrics.errors], np.float64)
            n = len(errs)
            fin = np.sort(np.clip(errs[np.isfinite(errs)], lo, hi))
            xs = np.concatenate([[lo], np.repeat(fin, 2), [hi]])
            ys = np.concatenate([[0.0], np.repeat(np.arange(len(fin) + 1) / max(n, 1), 2)[1:]])
            style = "--" if o.spec.is_oracle else "-"
            ax.plot(xs, ys, style, color=COLORS[i % len(COLORS)], lw=1.6, label=_label(o))
        for th in thresholds:
            ax.axvline(th[k], color="#999", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_xlim(lo, hi)
        ax.set_ylim(0, 1.0)
        ax.set_xlabel(f"{'translation' if k == 0 else 'rotation'} error ({unit})")
        ax.set_ylabel("share of queries")
        ax.grid(True, which="both", alpha=0.25)
    axes[1].legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return fig


def funnel_rows(res: "AblationResult") -> list[dict[str, Any]]:
    """Per run: the share of queries that still have a good view (<= d m, <= 45° yaw) after each stage."""
    out = []
    last = res.table.thresholds[-1]
    for row, o in zip(res.table.rows, res.runs):
        f = row.funnel
        rec = {"label": _label(o), "oracle": o.spec.is_oracle, "k": row.retrieval_k}
        for d in FUNNEL_D:
            for key in ("topk", "prior", "chosen"):
                s = f.get(f"gt_in_{key}_{d}m" if key != "chosen" else f"gt_chosen_{d}m")
                rec[f"{key}_{d}"] = None if s is None else s["fraction"]
        dist = f.get("gt_chosen_dist_m")
        rec["chosen_dist_median"] = None if dist is None else dist["median"]
        inl = [r.n_inliers for r in o.results if r.status == "ok"]
        rec["inliers_median"] = float(np.median(inl)) if inl else None
        n = max(len(o.results), 1)
        rec["ok"] = sum(r.status == "ok" for r in o.results) / n
        rec["within_last"] = row.metrics["recall"][-1]
        rec["last"] = last
        out.append(rec)
    return out


def funnel_figure(frows: Sequence[dict[str, Any]], d: int = 25) -> "Figure":
    stages = [(f"topk_{d}", f"retrieval top-k ≤ {d} m"), (f"prior_{d}", f"after the prior filter ≤ {d} m"),
              (f"chosen_{d}", f"chosen view ≤ {d} m"), ("ok", "localized (ok)"), ("within_last", "within the last threshold")]
    fig = _new_figure(11, 0.5 + 0.45 * len(frows) * 1.2 + 1.0)
    ax = fig.subplots()
    n = len(frows)
    h = 0.8 / len(stages)
    cmap = ("#4c72b0", "#55a868", "#c44e52", "#8172b2", "#ccb974")
    for j, (key, name) in enumerate(stages):
        vals = [r[key] if r[key] is not None else 0.0 for r in frows]
        ys = np.arange(n) + (j - (len(stages) - 1) / 2) * h
        ax.barh(ys, vals, height=h * 0.95, color=cmap[j], label=name)
        for y, r in zip(ys, frows):
            if r[key] is None:
                ax.text(0.005, y, "n/a", va="center", fontsize=6, color="#777")
    ax.set_yticks(np.arange(n))
    ax.set_yticklabels([r["label"] for r in frows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("share of queries")
    ax.grid(True, axis="x", alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), fontsize=8, ncol=len(stages), frameon=False)
    fig.tight_layout()
    return fig


def _roads(res: "AblationResult"):
    """The dataset's roads in the local frame, or None (no roads.osm, not georeferenced, unreadable)."""
    ds = res.dataset
    p = ds.roads_path
    if p is None or not p.is_file() or not ds.info.crs:
        return None
    from meshloc.errors import MeshlocError
    from meshloc.mapping.roads import load_roads

    try:
        return load_roads(p, ds.info.crs, ds.frame.origin)
    except (MeshlocError, ValueError):
        return None


def map_figure(res: "AblationResult", o: "RunOutcome") -> tuple["Figure", str]:
    """Top view: roads, map views, and per query GT -> estimate (and GT -> prior); a caption."""
    fig = _new_figure(9, 8)
    ax = fig.subplots()
    roads = _roads(res)
    if roads is not None:
        for seg in roads.segments:
            ax.plot(seg[:, 0], seg[:, 1], color="#b8b8b8", lw=2.2, solid_capstyle="round", zorder=1)
    vxy = res.map.views[["x", "y"]].to_numpy(np.float64)
    ax.scatter(vxy[:, 0], vxy[:, 1], s=4, color="#8fb8de", zorder=2, label=f"map views ({len(vxy)})")
    gt = res.gt
    gxy = np.array([gt[n].center[:2] for n in res.names])
    pri = [res.dataset.priors.get(n) for n in res.names]
    pxy = np.array([p.local_xyz[:2] if p is not None and p.local_xyz is not None else (np.nan, np.nan) for p in pri])
    by = {r.name: r for r in o.results}
    est = np.array([by[n].pose.center[:2] if by.get(n) is not None and by[n].pose is not None else (np.nan, np.nan)
                    for n in res.names])
    for g, p in zip(gxy, pxy):
        if np.all(np.isfinite(p)):
            ax.plot([g[0], p[0]], [g[1], p[1]], color="#ff9f40", lw=0.8, zorder=3)
    for g, e in zip(gxy, est):
        if np.all(np.isfinite(e)):
            ax.plot([g[0], e[0]], [g[1], e[1]], color="#1f4fb4", lw=1.0, zorder=4)
    ok = np.all(np.isfinite(est), axis=1)
    ax.scatter(pxy[:, 0], pxy[:, 1], s=22, marker="^", color="#ff9f40", zorder=5, label="prior (GNSS)")
    ax.scatter(gxy[ok, 0], gxy[ok, 1], s=34, facecolor="#2ca02c", edgecolor="k", lw=0.5, zorder=6,
               label="ground truth (localized)")
    ax.scatter(gxy[~ok, 0], gxy[~ok, 1], s=40, facecolor="none", edgecolor="#d62728", lw=1.4, zorder=6,
               label="ground truth (no fix)")
    ax.scatter(est[ok, 0], est[ok, 1], s=26, marker="x", color="#1f4fb4", zorder=7, label=f"estimate ({_label(o)})")
    pts = [vxy, gxy, pxy[np.all(np.isfinite(pxy), axis=1)]]
    allp = np.concatenate([p for p in pts if len(p)])
    lo, hi = allp.min(0), allp.max(0)
    pad = 0.06 * max(hi - lo) + 5
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x / easting (m, local)")
    ax.set_ylabel("y / northing (m, local)")
    ax.grid(True, alpha=0.2)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    off = int(np.sum(ok & ~((est[:, 0] >= lo[0] - pad) & (est[:, 0] <= hi[0] + pad)
                            & (est[:, 1] >= lo[1] - pad) & (est[:, 1] <= hi[1] + pad))))
    cap = ("roads from " + _e(Path(str(roads.source)).name) if roads is not None else "no roads.osm in the dataset")
    if off:
        cap += f"; {off} estimate(s) fall outside the plotted area (their lines leave the frame)"
    return fig, cap


def reliability_points(o: "RunOutcome", target: tuple[float, float] = CONFIDENCE_TARGET) -> tuple[list, list]:
    """(confidences, within ``target``) of a run's ok answers that carry a confidence."""
    errs = {e.name: e for e in o.metrics.errors}
    conf, ok = [], []
    for r in o.results:
        e = errs.get(r.name)
        if r.status == "ok" and r.confidence is not None and e is not None:
            conf.append(r.confidence)
            ok.append(e.t_m <= target[0] and e.r_deg <= target[1])
    return conf, ok


def reliability_figure(conf: Sequence[float], ok: Sequence[bool], n_bins: int = 10) -> tuple["Figure", float]:
    """Observed share within the target per confidence bin (bars, with counts) against the diagonal."""
    from meshloc.localization.confidence import expected_calibration_error

    ece, bins = expected_calibration_error(conf, ok, n_bins)
    fig = _new_figure(5.5, 4.6)
    ax = fig.subplots()
    ax.plot([0, 1], [0, 1], ls="--", color="#888", lw=1, label="perfect calibration")
    for b in bins:
        ax.bar((b["lo"] + b["hi"]) / 2, b["accuracy"], width=(b["hi"] - b["lo"]) * 0.9, color="#4c72b0",
               alpha=0.8, edgecolor="#1d3b6b")
        ax.plot((b["lo"] + b["hi"]) / 2, b["confidence"], "o", color="#d62728", ms=4)
        ax.text((b["lo"] + b["hi"]) / 2, min(b["accuracy"] + 0.02, 0.97), str(b["n"]), ha="center", fontsize=7)
    ax.plot([], [], "o", color="#d62728", ms=4, label="mean confidence in the bin")
    ax.bar([], [], color="#4c72b0", label="observed share within the target")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("confidence")
    ax.set_ylabel(f"share within ({CONFIDENCE_TARGET[0]:g} m, {CONFIDENCE_TARGET[1]:g}°)")
    ax.set_title(f"ECE {ece:.3f} over {len(conf)} fixes" if conf else "no fix with a confidence", fontsize=10)
    ax.legend(loc="upper left", fontsize=7)
    ax.grid(True, alpha=0.25)
    fig.tight_layout()
    return fig, ece


def reliability_html(res: "AblationResult") -> str:
    """The pooled reliability diagram of the non-oracle runs and each run's ECE."""
    from meshloc.localization.confidence import expected_calibration_error

    pooled_c, pooled_ok, rows = [], [], []
    for o in res.runs:
        c, ok = reliability_points(o)
        if not o.spec.is_oracle:
            pooled_c += c
            pooled_ok += ok
        ece = expected_calibration_error(c, ok)[0] if c else None
        rows.append(f"<tr><td>{_e(_label(o))}</td><td class='num'>{len(c)}</td><td class='num'>"
                    f"{'–' if not c else f'{sum(ok)}'}</td><td class='num'>"
                    f"{'–' if ece is None else f'{ece:.3f}'}</td></tr>")
    if not pooled_c:
        return "<p>No fix carries a confidence (verification was off).</p>"
    fig, _ = reliability_figure(pooled_c, pooled_ok)
    m, d = CONFIDENCE_TARGET
    return (f"<figure>{_img(figure_png(fig), 'image/png', 'reliability diagram')}<figcaption>Reliability of "
            f"the confidence of every ok answer of the non-oracle runs: per bin of confidence, the share "
            f"within ({m:g} m, {d:g}°) (bars; the count above) and the bin's mean confidence (dots). ECE: "
            "the bin-size-weighted mean of |share - confidence|.</figcaption></figure>"
            "<table><tr><th>Run</th><th>fixes with a confidence</th><th>within "
            f"({m:g} m, {d:g}°)</th><th>ECE</th></tr>{''.join(rows)}</table>")


# ---------------------------------------------------------------------------- HTML parts
def table_html(res: "AblationResult") -> str:
    t = res.table
    cols = t.columns
    head = "".join(f"<th>{_e(c)}</th>" for c in ["Initialization", "Matcher"] + [c.label for c in cols])
    body = []
    cells = t.cells()
    groups = [r.init for r in t.rows]
    for i, (row, rc) in enumerate(zip(t.rows, cells)):
        tds = []
        if i == 0 or groups[i - 1] != row.init:
            span = 1  # rows of one initialization are consecutive (AblationSpec.runs orders them so)
            while i + span < len(groups) and groups[i + span] == row.init:
                span += 1
            tds.append(f'<td rowspan="{span}">{_e(row.init)}</td>')
        tds.append(f"<td>{_e(row.matcher)}</td>")
        for text, g, o in rc:
            s = _e(text)
            if g:
                s = f"<u>{s}</u>"
            if o:
                s = f"<b>{s}</b>"
            tds.append(f'<td class="num">{s}</td>')
        cls = ' class="oracle"' if row.oracle else ""
        body.append(f"<tr{cls}>{''.join(tds)}</tr>")
    return (f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"
            f'<p class="caption">{_e(t.caption())}</p>')


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.0f} %"


def funnel_html(res: "AblationResult", frows: Sequence[dict[str, Any]]) -> str:
    from meshloc.evaluation.funnel import funnel_sentence

    head = ("<tr><th rowspan=2>Run</th><th rowspan=2>k</th><th colspan=2>retrieval top-k</th>"
            "<th colspan=2>after prior filter</th><th colspan=2>chosen view</th><th rowspan=2>median chosen-view "
            "distance (m)</th><th rowspan=2>median inliers (ok)</th><th rowspan=2>ok</th>"
            f"<th rowspan=2>within ({frows[0]['last'][0]:g} m, {frows[0]['last'][1]:g}°)</th></tr><tr>"
            + "".join(f"<th>≤ {d} m</th>" for _ in range(3) for d in FUNNEL_D) + "</tr>")
    body = []
    for r in frows:
        cells = [f"<td>{_e(r['label'])}</td>", f'<td class="num">{"–" if r["k"] is None else r["k"]}</td>']
        for key in ("topk", "prior", "chosen"):
            cells += [f'<td class="num">{_pct(r[f"{key}_{d}"])}</td>' for d in FUNNEL_D]
        cd = r["chosen_dist_median"]
        cells.append(f'<td class="num">{"–" if cd is None else f"{cd:.1f}"}</td>')
        im = r["inliers_median"]
        cells.append(f'<td class="num">{"–" if im is None else f"{im:.0f}"}</td>')
        cells += [f'<td class="num">{_pct(r["ok"])}</td>', f'<td class="num">{_pct(r["within_last"])}</td>']
        body.append(f"<tr>{''.join(cells)}</tr>")
    sentences = []
    for row, o in zip(res.table.rows, res.runs):
        s = funnel_sentence(row.funnel, o.spec.funnel_run(row.metrics["recall"][-1], res.table.thresholds[-1]))
        sentences.append(f'<p class="sentence"><b>{_e(_label(o))}</b>: {_e(s)}.</p>')
    note = ("A stage keeps a query while some view within d metres (3D) and 45° of yaw of its ground truth is "
            "still in the list: the retrieval list (k views), the views left by the prior filter (SNN / SNNr), "
            "and the single view the initialization hands to the refinement (LFr's choice, or the top-1).")
    return (f"<table>{head}{''.join(body)}</table><p class='caption'>{_e(note)}</p>" + "".join(sentences))


def reasons_html(res: "AblationResult") -> str:
    rows = []
    for o in res.runs:
        c = Counter(r.reason.split(":")[0] for r in o.results if r.reason)
        txt = ", ".join(f"{k}: {v}" for k, v in c.most_common()) or "–"
        rows.append(f"<tr><td>{_e(_label(o))}</td><td class='num'>{sum(r.status == 'ok' for r in o.results)}"
                    f"/{len(o.results)}</td><td>{_e(txt)}</td><td><code>{_e(o.folder.relative_to(res.out_dir))}"
                    f"</code></td></tr>")
    return ("<table><tr><th>Run</th><th>ok</th><th>no_fix reasons</th><th>results folder</th></tr>"
            + "".join(rows) + "</table>")


def pick_queries(o: "RunOutcome", n: int = N_MATCH_IMAGES) -> tuple[list[str], list[str]]:
    """(best, worst) query names: the ok ones with the smallest errors; the largest errors, no_fix first."""
    errs = sorted(o.metrics.errors, key=lambda e: (e.t_m / 1.0 + e.r_deg / 10.0, e.name))
    ok = [e for e in errs if math.isfinite(e.t_m)]
    best = [e.name for e in ok[:n]]
    worst = [e.name for e in reversed(errs) if e.name not in best][:n]
    return best, worst


def matches_html(res: "AblationResult", o: "RunOutcome") -> str:
    best, worst = pick_queries(o)
    errs = {e.name: e for e in o.metrics.errors}
    by = {r.name: r for r in o.results}
    parts = []
    for title, names in (("Best", best), ("Worst", worst)):
        for n in names:
            e, r = errs[n], by.get(n)
            err = "no fix" if not math.isfinite(e.t_m) else f"{e.t_m:.2f} m, {e.r_deg:.2f}°"
            why = f" — {r.reason}" if r is not None and r.reason else ""
            cap = f"{title}: {n} ({err}; {r.n_inliers if r else 0} inliers / {r.n_matches if r else 0} matches){why}"
            jpg = res.match_images.get((o.spec.key, n))
            body = _img(jpg, "image/jpeg", cap) if jpg else "<p class='caption'>(no match image: the query was not attempted)</p>"
            parts.append(f"<figure>{body}<figcaption>{_e(cap)}</figcaption></figure>")
    if not parts:
        return "<p>No queries.</p>"
    return "".join(parts)


def map_info_html(res: "AblationResult") -> str:
    mf = res.map.manifest
    s, c, d = mf.get("sampler", {}), mf.get("counts", {}), mf.get("descriptor", {})
    items = [
        ("map", str(res.map.root)), ("views", f"{c.get('n_views')} from {c.get('n_points')} points "
                                              f"(dropped: {c.get('dropped')})"),
        ("sampler", f"{s.get('kind')}: spacing {s.get('spacing')} m, grid spacing {s.get('grid_spacing')}, "
                    f"{s.get('yaws')} yaws, height {s.get('height')} m, pitch {s.get('pitch')}°"),
        ("camera", mf.get("camera")), ("renderer", mf.get("renderer")),
        ("descriptor", f"{d.get('name')} (dim {d.get('dim')})"),
        ("dataset", f"{res.dataset.info.name} ({res.dataset.root}); {len(res.names)} queries with ground truth"),
    ]
    return "<table>" + "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in items) + "</table>"


def build_report_html(res: "AblationResult") -> str:
    t = res.table
    h = t.headline() if t.rows else 0
    head_run = res.runs[h]
    frows = funnel_rows(res)
    cdf_png = figure_png(cdf_figure(res.runs, t.thresholds))
    funnel_png = figure_png(funnel_figure(frows))
    map_fig, map_cap = map_figure(res, head_run)
    map_png = figure_png(map_fig)
    when = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    cmd = f"<pre>{_e(res.command)}</pre>" if res.command else ""
    shared = ", ".join(f"{k} {v} computed / {res.work_hits.get(k, 0)} shared" for k, v in sorted(res.work_counts.items()))
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>meshloc ablation: {_e(res.dataset.info.name)}</title><style>{CSS}</style></head><body>",
        f"<h1>meshloc ablation — {_e(res.dataset.info.name)}</h1>",
        f"<p class='meta'>{len(res.runs)} runs × {len(res.names)} queries in {res.seconds:.0f} s; written {when}. "
        f"Headline run (best non-oracle row): <b>{_e(_label(head_run))}</b>.</p>{cmd}",
        "<h2>Results</h2>", table_html(res),
        "<h2>Funnel: where queries are lost</h2>", funnel_html(res, frows),
        f"<figure>{_img(funnel_png, 'image/png', 'funnel')}<figcaption>Share of queries that keep a view within "
        "25 m and 45° of the ground truth after each initialization stage, then the share localized and the "
        "share within the last threshold.</figcaption></figure>",
        "<h2>Error distributions</h2>",
        f"<figure>{_img(cdf_png, 'image/png', 'error CDFs')}<figcaption>Cumulative share of all queries "
        "(no_fix included: a curve ends at the share of ok queries) with a translation / rotation error up to x; "
        "dotted lines: the thresholds; dashed curves: oracle rows.</figcaption></figure>",
        "<h2>Confidence</h2>", reliability_html(res),
        "<h2>Map</h2>",
        f"<figure>{_img(map_png, 'image/png', 'map')}<figcaption>Ground truth, GNSS prior (orange lines: prior "
        f"error) and the estimates of {_e(_label(head_run))} (blue lines: estimate error), over the sampled map "
        f"views; {map_cap}.</figcaption></figure>",
        map_info_html(res),
        f"<h2>Matches: best and worst queries of {_e(_label(head_run))}</h2>",
        "<p class='caption'>Query (left) and the render at the refinement pose (right); green: PnP inliers, "
        "red: other matches.</p>",
        matches_html(res, head_run),
        "<h2>Runs</h2>", reasons_html(res),
        f"<p class='caption'>Shared work: {_e(shared or 'off (each run computed everything itself)')}. Timings are "
        "those of standalone runs: a cache hit is charged the seconds its first computation took.</p>",
        "</body></html>",
    ]
    return "\n".join(parts)


def write_report(res: "AblationResult", path: str | Path) -> Path:
    path = Path(path)
    write_text_atomic(path, build_report_html(res))
    return path
