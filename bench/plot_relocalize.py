"""Draw bench/results/relocalize.json: query time against the database size, with COLMAP's time per photo
(at mri3d's image size and feature budget, and at its best: full size, 8,000 features).

    python bench/plot_relocalize.py [--json bench/results/relocalize.json] [--out docs/relocalize_latency.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=str(ROOT / "bench" / "results" / "relocalize.json"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "relocalize_latency.png"))
    args = ap.parse_args()
    r = json.loads(Path(args.json).read_text())
    n = [s["images"] for s in r["sizes"]]
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.semilogx(n, [s["query_s_p50"] for s in r["sizes"]], "o-", label="mri3d p50")
    ax.semilogx(n, [s["query_s_p99"] for s in r["sizes"]], "s--", label="mri3d p99")
    ax.semilogx(n, [s["first_query_s"] for s in r["sizes"]], "x:", label="mri3d first query (builds the index)")
    if all("query_cpu_s_p50" in s for s in r["sizes"]):
        ax.semilogx(n, [s["query_cpu_s_p50"] for s in r["sizes"]], "d-.", label="mri3d CPU time p50 (all threads)")
    configs = (r.get("colmap") or {}).get("configs") or {}
    for (key, run), style in zip(configs.items(), ("-", "--")):
        s = run.get("summary") or {}
        if s.get("seconds_median"):
            ax.axhline(s["seconds_median"], color="k", lw=0.8, ls=style,
                       label=f"{run['config']['label']} (7 true-place views only)")
    ax.axhline(0.3, color="r", lw=0.6, ls="-.", label="target p50 at 1,000 (0.3 s wall, issue 16)")
    ax.axhline(0.4, color="m", lw=0.6, ls=":", label="target CPU at 1,000 (0.4 CPU-s, issue 16)")
    ax.set_xlabel("stored images")
    ax.set_ylabel("seconds per 1280x960 photo (2 cores)")
    ax.set_title("Relocalisation latency against the database size")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, 0.93))
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)


if __name__ == "__main__":
    main()
