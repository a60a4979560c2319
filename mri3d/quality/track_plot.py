"""A picture of a stored drive: camera positions in ENU, headings, and their 1-sigma ellipses."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mri3d import catalog
from mri3d.db.store import Store


def plot_drive(store: Store, out_path: str | Path, drive: str | None = None) -> Path:
    """Write a PNG map (east/north, metres) of every pair's left camera; returns the path.

    Colour is the horizontal 1-sigma of the pose (metres); arrows point along
    the optical axis; the ellipses are the 1-sigma east/north covariance.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    listing = catalog.list_pairs(store, catalog.PairQuery(drive=drive, limit=1000))
    pairs = [catalog.pair_json(store, item["id"]) for item in listing["items"]]
    if not pairs:
        raise ValueError("no pairs to plot")
    enu = np.array([p["left"]["position"]["enu_m"] for p in pairs])
    axis = np.array([np.array(p["left"]["R_enu_from_cam"])[:, 2] for p in pairs])
    cov = np.array([np.array(p["left"]["covariance"]["matrix"])[:2, :2] for p in pairs])
    sigma_h = np.sqrt(cov[:, 0, 0] + cov[:, 1, 1])
    fig, ax = plt.subplots(figsize=(9, 6), dpi=110)
    for c, S in zip(enu, cov):
        w, V = np.linalg.eigh(S)
        ax.add_patch(Ellipse(c[:2], 2 * np.sqrt(w[1]), 2 * np.sqrt(w[0]),
                             angle=np.degrees(np.arctan2(V[1, 1], V[0, 1])), fill=False, lw=0.5, alpha=0.4))
    low, high = float(sigma_h.min()), float(sigma_h.max())
    if high - low < 1e-3:  # all alike: a readable scale around the one value
        low, high = low - 0.05, high + 0.05
    sc = ax.scatter(enu[:, 0], enu[:, 1], c=sigma_h, cmap="viridis", vmin=low, vmax=high, s=18, zorder=3)
    span = max(np.ptp(enu[:, 0]), np.ptp(enu[:, 1]), 1.0)
    ax.quiver(enu[:, 0], enu[:, 1], axis[:, 0], axis[:, 1], angles="xy", scale_units="xy",
              scale=1.0 / (0.04 * span), width=0.003, color="tab:red", zorder=4)
    fig.colorbar(sc, ax=ax, label="horizontal 1-sigma of the camera position (m)", format="%.3f", shrink=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m, project ENU)")
    ax.set_ylabel("north (m, project ENU)")
    names = sorted({p["drive"] for p in pairs})
    ax.set_title(f"{', '.join(names)}: {len(pairs)} pairs, left cameras (arrows: optical axis; ellipses: 1-sigma)")
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    out_path = Path(out_path)
    fig.savefig(out_path)
    plt.close(fig)
    return out_path
