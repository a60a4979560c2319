"""Check-point accuracy (Liu et al. Tables 1-2): measured points against independent truth.

A check-point file is JSON: ``{"crs": "EPSG:4979", "points": [{"id": "P1",
"xyz": [...], "pair_id": 3, "left_px": [u, v], "right_px": [u, v]?} or
{"id", "xyz", "observations": [{"image_id", "px"}, ...]}]}``. ``xyz`` is in
``crs`` (x/easting/longitude first, as pyproj's ``always_xy`` orders it;
``enu`` means the project's own frame). Each point is measured as the
measurement service would, and its error (measured - true) is reported in
ENU with the object distance and the error over its predicted sigma.

The table is strict JSON: a figure that is not finite (a NEES over a singular
covariance) is null, never NaN or Infinity; a true coordinate outside its
CRS's domain (pyproj answers inf) is refused.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mri3d.catalog import check_id, project_frame
from mri3d.db.store import Store
from mri3d.errors import GeometryError, InputError, NotFoundError
from mri3d.frames.geodesy import geodetic_from_crs
from mri3d.measure import rays


@dataclass(frozen=True)
class CheckPoint:
    id: str
    truth_enu: np.ndarray
    spec: dict


def load_checkpoints(path: str | Path, store: Store) -> list[CheckPoint]:
    """Read a check-point file; truth converted into the project's ENU frame."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise InputError(f"{path} does not exist", "checkpoints") from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"{path} is not valid JSON: {exc}", "checkpoints") from exc
    return checkpoints_from(obj, store)


def checkpoints_from(obj, store: Store) -> list[CheckPoint]:
    """Check points from the parsed JSON object (the file's or a request body's)."""
    if not isinstance(obj, dict) or not isinstance(obj.get("points"), list) or not obj["points"]:
        raise InputError("must be an object with a non-empty 'points' list", "checkpoints")
    crs = obj.get("crs", "enu")
    if not isinstance(crs, str):
        raise InputError("must be a CRS string or 'enu'", "crs")
    points = []
    for k, p in enumerate(obj["points"]):
        xyz = np.asarray(p.get("xyz") if isinstance(p, dict) else None, dtype=float) if isinstance(p, dict) else None
        if xyz is None or xyz.shape != (3,) or not np.all(np.isfinite(xyz)):
            raise InputError("needs xyz: three finite numbers", f"points[{k}].xyz")
        points.append((str(p.get("id", k)), xyz, p))
    frame = project_frame(store, _project_id(store, points[0][2]))
    out = []
    for k, (pid, xyz, p) in enumerate(points):
        truth = xyz if crs == "enu" else frame.enu_from_geodetic(*geodetic_from_crs(crs, xyz[None])[0])[0]
        if not np.all(np.isfinite(truth)):
            raise InputError(f"{xyz.tolist()} lies outside the domain of {crs}", f"points[{k}].xyz")
        out.append(CheckPoint(pid, np.asarray(truth, float), p))
    return out


def finite(value):
    """``value`` (a float, or lists and dicts of them) with NaN and infinities as None: strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [finite(v) for v in value]
    return value


def _project_id(store: Store, spec: dict) -> int:
    """The project of the images a check point is measured in."""
    if "observations" in spec and spec["observations"]:
        image_id = spec["observations"][0].get("image_id")
    else:
        pair = store.get_pair(check_id(int(spec.get("pair_id", 0)), "pair_id"))
        if pair is None:
            raise NotFoundError(f"no pair with id {spec.get('pair_id')}", "pair_id")
        return pair["project_id"]
    row = store.get_image(check_id(int(image_id or 0), "image_id"))
    if row is None:
        raise NotFoundError(f"no image with id {image_id}", "image_id")
    return row["project_id"]


def _measure(store: Store, spec: dict, k: int) -> rays.PointMeasurement:
    if "observations" in spec:
        return rays.measure_observations(store, spec["observations"], spec.get("sigma_px"))
    if "pair_id" not in spec or "left_px" not in spec:
        raise InputError("needs pair_id with left_px, or observations", f"points[{k}]")
    return rays.measure_in_pair(store, spec["pair_id"], spec["left_px"], spec.get("right_px"),
                                   spec.get("sigma_px"))


def accuracy_table(store: Store, checkpoints: list[CheckPoint]) -> dict:
    """Per point: ENU error (m), object distance, error/sigma; summary: mean, RMS, max per axis."""
    rows, refused = [], []
    for k, cp in enumerate(checkpoints):
        try:
            p = _measure(store, cp.spec, k)
        except GeometryError as exc:
            refused.append({"id": cp.id, "reason": exc.reason})
            continue
        err = p.X_enu - cp.truth_enu
        sigma = np.sqrt(np.diag(p.result.cov_total))
        rows.append({"id": cp.id, "error_enu_m": err.tolist(), "error_3d_m": float(np.linalg.norm(err)),
                     "object_distance_m": float(np.min(p.result.ranges_m)), "sigma_enu_m": sigma.tolist(),
                     "normalised_error": (err / sigma).tolist(),
                     "nees": float(err @ np.linalg.solve(p.result.cov_total, err)),
                     "measured_enu_m": p.X_enu.tolist(), "true_enu_m": cp.truth_enu.tolist()})
    if not rows:
        raise GeometryError("no check point could be measured", "checkpoints")
    E = np.array([r["error_enu_m"] for r in rows])
    Z = np.array([r["normalised_error"] for r in rows])
    axes = ("e", "n", "u")
    summary = {
        "count": len(rows), "refused": refused,
        "mean_m": dict(zip(axes, E.mean(axis=0).tolist())),
        "rms_m": dict(zip(axes, np.sqrt((E**2).mean(axis=0)).tolist())),
        "max_abs_m": dict(zip(axes, np.abs(E).max(axis=0).tolist())),
        "rms_3d_m": float(np.sqrt((E**2).sum(axis=1).mean())),
        "rms_normalised": dict(zip(axes, np.sqrt((Z**2).mean(axis=0)).tolist())),
        "mean_nees": float(np.mean([r["nees"] for r in rows])),
    }
    return finite({"points": rows, "summary": summary})


def write_outputs(table: dict, out_dir: str | Path) -> dict[str, str]:
    """accuracy.json, accuracy.csv and accuracy.png (error vectors in plan, error against range)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "accuracy.json").write_text(json.dumps(table, indent=1))
    with open(out / "accuracy.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "de_m", "dn_m", "du_m", "d3_m", "object_distance_m", "sigma_e_m", "sigma_n_m",
                    "sigma_u_m", "de_over_sigma", "dn_over_sigma", "du_over_sigma"])
        for r in table["points"]:
            w.writerow([r["id"], *r["error_enu_m"], r["error_3d_m"], r["object_distance_m"], *r["sigma_enu_m"],
                        *r["normalised_error"]])
    _plot(table, out / "accuracy.png")
    return {k: str(out / f"accuracy.{k}") for k in ("json", "csv", "png")}


def _plot(table: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T = np.array([r["true_enu_m"] for r in table["points"]])
    E = np.array([r["error_enu_m"] for r in table["points"]])
    rng = np.array([r["object_distance_m"] for r in table["points"]])
    S = np.array([r["sigma_enu_m"] for r in table["points"]])
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5), dpi=110)
    scale = 0.1 * max(np.ptp(T[:, 0]), np.ptp(T[:, 1]), 1e-3) / max(np.abs(E[:, :2]).max(), 1e-12)
    ax1.scatter(T[:, 0], T[:, 1], s=10, c="k")
    ax1.quiver(T[:, 0], T[:, 1], E[:, 0], E[:, 1], angles="xy", scale_units="xy", scale=1 / scale, color="tab:red")
    ax1.set_aspect("equal")
    ax1.set_title(f"true positions; horizontal errors as arrows (scaled x{scale:.3g})")
    ax1.set_xlabel("east (m)")
    ax1.set_ylabel("north (m)")
    for k, (name, color) in enumerate(zip(("east", "north", "up"), ("tab:blue", "tab:orange", "tab:green"))):
        ax2.scatter(rng, E[:, k], s=12, color=color, label=f"{name} error")
        order = np.argsort(rng)
        ax2.plot(rng[order], S[order, k], color=color, lw=0.8, ls="--")
        ax2.plot(rng[order], -S[order, k], color=color, lw=0.8, ls="--")
    ax2.axhline(0, color="k", lw=0.5)
    ax2.set_xlabel("object distance (m)")
    ax2.set_ylabel("error (m); dashed: predicted +-1 sigma")
    s = table["summary"]
    ax2.set_title(f"{s['count']} check points, RMS 3D {s['rms_3d_m']:.4f} m, mean NEES {s['mean_nees']:.2f}")
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
