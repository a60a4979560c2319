"""A drive audit (``mri3d.quality.audit.audit_drive``) as files: ``audit.json``, PNG plots and ``report.html``.

The HTML is self-contained (the plots are embedded as base64 PNG); the same
PNGs are written beside it.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import numpy as np

PLOTS = ("dop_track", "y_parallax_track", "y_parallax_histogram", "quality_map")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _track_x(pairs: list[dict]) -> np.ndarray:
    return np.array([p["time"]["since_origin_s"] for p in pairs])


def _plot_dop(audit: dict, path: Path) -> None:
    plt = _plt()
    pairs = audit["pairs"]
    t = _track_x(pairs)
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
    for k, r in enumerate(audit["ranges_m"]):
        pdop = np.array([p["dop"][k].get("dop", {}).get("PDOP", np.nan) for p in pairs])
        line, = ax.plot(t, pdop, "o-", ms=4, label=f"{r:g} m")
        finite = pdop[np.isfinite(pdop)]
        if finite.size:
            ax.annotate(f"{np.median(finite):.3g}", (t[-1], finite[-1]), textcoords="offset points", xytext=(6, 0),
                        va="center", fontsize=8, color=line.get_color())
    ax.set_yscale("log")
    ax.set_xlabel("time since the drive's origin (s)")
    ax.set_ylabel("PDOP (m per pixel of image noise)")
    ax.set_title("PDOP of a point on the left optical axis, by range")
    ax.legend(title="range", loc="center left", bbox_to_anchor=(1.06, 0.5))
    ax.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_y_track(audit: dict, path: Path) -> None:
    plt = _plt()
    pairs = audit["pairs"]
    t = _track_x(pairs)
    med = np.array([p["y_parallax"].get("median_abs_px", np.nan) for p in pairs], dtype=float)
    rms = np.array([p["y_parallax"].get("rms_px", np.nan) for p in pairs], dtype=float)
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
    ax.plot(t, med, "o-", ms=4, label="median |y-parallax|")
    ax.plot(t, rms, "s-", ms=4, label="RMS y-parallax")
    limit = audit["thresholds"]["max_rms_px"]
    ax.axhline(limit, color="tab:red", ls="--", lw=1, label=f"RMS threshold {limit:g} px")
    failing = [i for i, p in enumerate(pairs) if p.get("failures")]
    if failing:
        ax.plot(t[failing], rms[failing], "x", color="tab:red", ms=10, mew=2, label="failing pair")
    top = np.nanmax(np.concatenate([rms, [limit]])) if np.any(np.isfinite(rms)) else limit
    ax.set_ylim(0, 1.15 * top)
    ax.set_xlabel("time since the drive's origin (s)")
    ax.set_ylabel("y-parallax (px)")
    ax.set_title("Tie-point y-parallax along the track (SIFT, rectified frame)")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_adjustment(audit: dict, path: Path) -> None:
    """Pose corrections of the latest adjustment along the track, and the left cameras' horizontal
    1-sigma before (direct) and after (adjusted)."""
    plt = _plt()
    ex = audit["adjustment"]["report"]["pose_corrections"]["exposures"]
    k = np.arange(len(ex))
    shift = np.array([e["shift_m"] for e in ex], float)
    rot = np.array([e["rotation_deg"] for e in ex], float)
    sh = lambda key: np.array([np.hypot(*(e[key] or [np.nan, np.nan])[:2]) for e in ex], float)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), dpi=110, sharex=True)
    a1.plot(k, shift, "o-", ms=3, label="position shift (m)")
    a1.set_ylabel("shift (m)")
    r = a1.twinx()
    r.plot(k, rot, "s-", ms=3, color="tab:orange", label="rotation (deg)")
    r.set_ylabel("rotation (deg)")
    a1.legend(loc="upper left", fontsize=8)
    r.legend(loc="upper right", fontsize=8)
    a1.set_title("Adjusted minus direct pose of each left camera")
    a1.grid(True, lw=0.3)
    a2.plot(k, sh("sigma_before_enu_m"), "o-", ms=3, label="direct (GNSS/INS)")
    a2.plot(k, sh("sigma_after_enu_m"), "s-", ms=3, label="adjusted")
    a2.set_ylim(bottom=0)
    a2.set_ylabel("horizontal 1-sigma (m)")
    a2.set_xlabel("exposure along the track")
    a2.legend(loc="best", fontsize=8)
    a2.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _adjustment_html(adj: dict | None) -> str:
    """The 'Adjustment' section: the latest ``mri3d adjust`` run of the drive, or a line saying there is none."""
    if not adj:
        return "<p>The drive has not been adjusted (<code>mri3d adjust</code>): its poses are the direct ones.</p>"
    rep = adj["report"]
    res, yp, pc = rep["image_residuals_px"], rep["y_parallax_px"], rep["pose_corrections"]
    ba = lambda d, key: f"{_fmt(d['before'][key])} &rarr; {_fmt(d['after'][key])}"
    rows = [
        ["run", f"{adj['run_id']} ({_fmt(adj['created_at'])}), {'applied' if adj['applied'] else 'report only'}"],
        ["options", _fmt(", ".join(f"{k}={v}" for k, v in (adj.get("options") or {}).items()))],
        ["exposures / observations / landmarks",
         f"{rep['exposures']} / {rep['observations']} ({rep['inlier_observations']} inliers) / {rep['landmarks']}"],
        ["image residual RMS (px), before &rarr; after", ba(res, "rms")],
        ["image residual median (px), before &rarr; after", ba(res, "median")],
        ["y-parallax RMS (px), before &rarr; after", ba(yp, "rms")],
        ["pose correction, position (m): median / max",
         f"{_fmt(pc['position_m']['median'])} / {_fmt(pc['position_m']['max'])}"],
        ["pose correction, rotation (deg): median / max",
         f"{_fmt(pc['rotation_deg']['median'], 4)} / {_fmt(pc['rotation_deg']['max'], 4)}"],
        ["iterations, sigma0", f"{rep['iterations']}, {_fmt(rep['sigma0'])}"],
    ]
    table = "<table><tbody>" + "".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in rows) + "</tbody></table>"
    parts = [table]
    b, m = rep.get("bias"), rep.get("mount")
    drive_rows = []
    if b:
        names = b["components"]
        vals = list(b["position_m"]) + list(b["attitude_deg"])
        sig = list(b["sigma_position_m"]) + list(b["sigma_attitude_deg"])
        drive_rows += [[n, v, s, "m" if i < 3 else "deg", "yes" if b["determined"][n] else "no"]
                       for i, (n, v, s) in enumerate(zip(names, vals, sig))]
    if m:
        names = m["components"]
        vals = list(m["lever_arm_m"]) + list(m["boresight_deg"])
        sig = list(m["sigma_lever_arm_m"]) + list(m["sigma_boresight_deg"])
        drive_rows += [[n, v, s, "m" if i < 3 else "deg", "yes" if m["determined"][n] else "no"]
                       for i, (n, v, s) in enumerate(zip(names, vals, sig))]
    if drive_rows:
        parts.append("<h3>Navigation bias (ENU) and mount correction (IMU axes)</h3>"
                     + _table(["component", "estimate", "1-sigma", "unit", "determined"], drive_rows))
    if rep.get("refused"):
        parts.append(f"<p><strong>Refused:</strong> {_fmt(rep['refused']['reason'])}</p>")
    for key, title in (("control", "Control points"), ("check", "Check points")):
        pts = rep.get(key) or {}
        if pts.get("count"):
            parts.append(f"<h3>{title} (estimated minus known, ENU m; RMS {_fmt(pts['rms_m'])} m)</h3>" + _table(
                ["name", "e", "n", "u", "|r|"],
                [[p["name"], *p["residual_enu_m"], p["residual_m"]] for p in pts["points"]]))
    return "".join(parts)


def _plot_histogram(audit: dict, path: Path) -> None:
    plt = _plt()
    h = audit["summary"]["y_parallax_histogram"]
    edges, counts = np.array(h["edges_px"]), np.array(h["counts"])
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
    ax.bar(edges[:-1], counts, width=np.diff(edges), align="edge", color="tab:blue", edgecolor="white", lw=0.3)
    s = audit["summary"]
    text = (f"{s['tie_points']} tie points in {s['pairs']} pairs\n"
            f"median of pair medians |y| = {s['y_parallax_median_abs_px']['median']:.3f} px\n"
            f"median of pair RMS = {s['y_parallax_rms_px']['median']:.3f} px\n"
            f"outside +-{edges[-1]:g} px: {h['below']} below, {h['above']} above")
    ax.text(0.02, 0.97, text, transform=ax.transAxes, va="top", fontsize=8,
            bbox={"boxstyle": "round", "fc": "white", "alpha": 0.85})
    ax.set_xlabel("y-parallax v_left - v_right (px)")
    ax.set_ylabel("tie points per 0.05 px")
    ax.set_title("y-parallax of every tie point of the drive")
    ax.grid(True, lw=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_map(audit: dict, path: Path) -> None:
    plt = _plt()
    pairs = audit["pairs"]
    enu = np.array([p["position"]["enu_m"] for p in pairs])
    rms = np.array([p["y_parallax"].get("rms_px", np.nan) for p in pairs], dtype=float)
    limit = audit["thresholds"]["max_rms_px"]
    fig, ax = plt.subplots(figsize=(8, 6.5), dpi=110)
    from matplotlib.colors import TwoSlopeNorm

    top = float(np.nanmax(rms)) if np.any(np.isfinite(rms)) else limit
    norm = TwoSlopeNorm(vmin=0.0, vcenter=limit, vmax=max(2.0 * limit, 1.05 * top))  # yellow at the threshold
    sc = ax.scatter(enu[:, 0], enu[:, 1], c=rms, cmap="RdYlGn_r", norm=norm, s=50, edgecolor="k", lw=0.4, zorder=3)
    failing = [i for i, p in enumerate(pairs) if p.get("failures")]
    if failing:
        ax.scatter(enu[failing, 0], enu[failing, 1], s=180, facecolor="none", edgecolor="tab:red", lw=2,
                   zorder=4, label="failing pair")
        ax.legend(loc="best", fontsize=8)
    for i in {0, len(pairs) - 1}:
        ax.annotate(f"pair {pairs[i]['pair_id']}", enu[i, :2], textcoords="offset points", xytext=(6, 6), fontsize=8)
    ax.margins(0.1)
    ax.set_aspect("equal", adjustable="datalim")
    bar = fig.colorbar(sc, ax=ax, label=f"RMS y-parallax (px); black line: threshold {limit:g} px", shrink=0.8)
    bar.ax.axhline(limit, color="k", lw=2)
    ax.set_xlabel("east (m, project ENU)")
    ax.set_ylabel("north (m, project ENU)")
    ax.set_title(f"{audit['drive']['name']}: left camera positions by quality")
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _fmt(value, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return html.escape(str(value))


def _table(header: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _html(audit: dict, images: dict[str, Path]) -> str:
    s, th, drive = audit["summary"], audit["thresholds"], audit["drive"]
    ranges = audit["ranges_m"]
    summary_rows = [
        ["drive", f"{drive['name']} (id {drive['id']})"],
        ["pairs audited", s["pairs"]], ["passing / failing", f"{s['passing']} / {s['failing']}"],
        ["tie points", s["tie_points"]],
        ["median |y-parallax| (px): median / max over pairs",
         f"{_fmt(s['y_parallax_median_abs_px']['median'])} / {_fmt(s['y_parallax_median_abs_px']['max'])}"],
        ["RMS y-parallax (px): median / max over pairs",
         f"{_fmt(s['y_parallax_rms_px']['median'])} / {_fmt(s['y_parallax_rms_px']['max'])}"],
        ["median |y-parallax| (m, at tie-point depth): median / max",
         f"{_fmt(s['y_parallax_median_abs_m']['median'], 4)} / {_fmt(s['y_parallax_median_abs_m']['max'], 4)}"],
        ["largest |y-parallax| (px)", s["y_parallax_max_abs_px"]],
        ["left horizontal pose 1-sigma (m): median / max",
         f"{_fmt(s['left_horizontal_pose_sigma_m']['median'])} / {_fmt(s['left_horizontal_pose_sigma_m']['max'])}"],
        *[[f"PDOP at {r:g} m (median, m/px)", s["pdop_median_by_range_m"][f"{r:g}"]] for r in ranges],
        ["thresholds", (f"RMS y-parallax &le; {th['max_rms_px']:g} px; tie points &ge; {th['min_tie_points']}; "
                        f"horizontal pose sigma &le; {th['max_sigma_h_m']:g} m")],
        ["skipped at ingest", ", ".join(f"{k}: {v}" for k, v in audit["ingest"]["skipped_by_reason"].items())
         or "none"],
    ]
    summary = "<table><tbody>" + "".join(
        f"<tr><th>{html.escape(str(k))}</th><td>{v if k == 'thresholds' else _fmt(v)}</td></tr>"
        for k, v in summary_rows) + "</tbody></table>"
    failing = (_table(["pair", "frame", "reasons"],
                      [[f["pair_id"], f["frame"], "; ".join(f["reasons"])] for f in audit["failing_pairs"]])
               if audit["failing_pairs"] else "<p>No pair fails the thresholds.</p>")
    per_pair = _table(
        ["pair", "frame", "t (s)", "tie points", "median |y| px", "RMS y px", "max |y| px", "sigma_h m",
         *[f"PDOP {r:g} m" for r in ranges], *[f"sigma total {r:g} m (m)" for r in ranges], "status"],
        [[p["pair_id"], p["frame"], p["time"]["since_origin_s"], p["y_parallax"]["tie_points"],
          p["y_parallax"].get("median_abs_px"), p["y_parallax"].get("rms_px"), p["y_parallax"].get("max_abs_px"),
          p["pose_sigma"]["left_horizontal_m"],
          *[d.get("dop", {}).get("PDOP") for d in p["dop"]],
          *[d.get("predicted_sigma_total", {}).get("total_m") for d in p["dop"]],
          "FAIL" if p.get("failures") else "ok"] for p in audit["pairs"]])
    figures = "".join(
        f'<figure><img alt="{name}" src="data:image/png;base64,'
        f'{base64.b64encode(path.read_bytes()).decode()}" data-file="{html.escape(path.name)}">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        for name, path, caption in [
            ("dop_track", images["dop_track"], ("PDOP (metres per pixel of image noise) of a point on the left "
             "optical axis at each range, along the track. For a stereo pair the depth DOP is sqrt(2) Z^2/(f b).")),
            ("y_parallax_track", images["y_parallax_track"], "Median |y-parallax| and RMS y-parallax per pair."),
            ("y_parallax_histogram", images["y_parallax_histogram"], "All tie points of the drive."),
            ("quality_map", images["quality_map"], "Left camera positions (ENU), coloured by RMS y-parallax."),
            *([("adjustment_track", images["adjustment_track"], ("The latest adjustment: pose corrections and "
                "horizontal pose sigmas along the track."))] if "adjustment_track" in images else []),
        ])
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>mri3d audit: {html.escape(drive['name'])}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 75em; color: #222; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }}
th, td {{ border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: left; }}
thead th {{ background: #eee; }}
figure {{ margin: 1em 0; }} img {{ max-width: 100%; }}
figcaption {{ font-size: 0.85em; color: #555; }}
</style></head><body>
<h1>Quality audit: {html.escape(drive['name'])}</h1>
<p>Y-parallax of SIFT tie points in the rectified frame, and the dilution of precision of a forward
intersection (Liu et al.). DOP is with unit image noise; predicted sigmas use {audit['sigma_px']:g} px image
noise and the stored pose covariance (ENU metres).</p>
<h2>Summary</h2>{summary}
<h2>Failing pairs</h2>{failing}
<h2>Adjustment</h2>{_adjustment_html(audit.get("adjustment"))}
<h2>Plots</h2>{figures}
<h2>Pairs</h2>{per_pair}
</body></html>
"""


def write_report(drive_audit: dict, out_dir) -> dict[str, Path]:
    """Write ``audit.json``, the PNG plots and ``report.html`` into ``out_dir``; their paths by name."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not drive_audit["pairs"]:
        raise ValueError("the drive audit has no pairs to report")
    paths: dict[str, Path] = {"audit_json": out / "audit.json"}
    paths["audit_json"].write_text(json.dumps(drive_audit, indent=2))
    plotters = {"dop_track": _plot_dop, "y_parallax_track": _plot_y_track,
                "y_parallax_histogram": _plot_histogram, "quality_map": _plot_map}
    if (adj := drive_audit.get("adjustment")) and adj["report"]["pose_corrections"].get("exposures"):
        plotters["adjustment_track"] = _plot_adjustment
    images = {}
    for name, plot in plotters.items():
        images[name] = out / f"{name}.png"
        plot(drive_audit, images[name])
    paths.update(images)
    paths["report_html"] = out / "report.html"
    paths["report_html"].write_text(_html(drive_audit, images))
    return paths
