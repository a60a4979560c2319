"""Out-of-sample calibration of the matcher's sigma_px against ground truth, with before/after figures.

``mri3d.vision.stereo_match`` reports ``sigma_px = hypot(SIGMA_SCALE sigma_noise_px, SIGMA_FLOOR_PX)``. This
script measures matcher errors against independent ground truth at seeded random pixels and fits the two
constants on one set, reporting on the others:

- ``motorcycle``: Middlebury 2014 Motorcycle, quarter size (fixtures/middlebury/motorcycle): left pixels
  with ``mask0nocc == 255`` and a finite ``disp0GT`` (disparity in px of this quarter-size image).
- ``aloe``: Middlebury 2006 Aloe, full size, as OpenCV ships it (fixtures/opencv_aloe): ``aloeGT.png``
  holds integer disparities in px of the full-size image, 0 = unknown (occluded or no data: skipped).
  Its integer rounding adds a uniform error of variance 1/12 px^2, so on Aloe the error is compared with
  ``sqrt(sigma_px^2 + 1/12)``, in the fit and in the report.
- ``synthetic``: a street scene of tests/synthetic/scene.py (ground, facades, boxes: depth edges) rendered
  for a 0.5 m stereo rig, then blurred (Gaussian PSF, sigma 0.8 px), with white noise (2 grey levels) and
  8-bit quantisation; true disparity from the scene's float64 ray cast, points hidden in the right view
  skipped.
- ``karlsruhe_y``: the real Karlsruhe drive (40 rectified pairs in ../shared/data if there, else the 10 of
  fixtures/): no disparity truth, but the rectified pairs have a constant residual y-parallax, so the
  deviation of each answer's y-parallax from its pair's median checks the vertical component (with
  ``sigma_px`` as its sigma: the match is two-dimensional, and the reported sigma is the along-line one).

Pixels (u, v) = (column, row), centre of the top-left pixel (0, 0); disparity ``u_left - u_right``.
The disparity search range is the measurement service's (a point 1 m away, ``mri3d.measure.rays.MIN_RANGE_M``)
where the calibration is known (Motorcycle, Karlsruhe) and 255 px (the 8-bit GT's range) on Aloe.

Fit: the two constants by maximum likelihood on all answers of the fit set, a Gaussian of the model's
sigma mixed with a uniform blunder component 100 px wide (its weight fitted along, not shipped).
Report per set: fraction answered, blunder rate (|error| > 3 px) and > 1 px, coverage (fraction with
|error| <= 1.96 sigma, 95 % expected), RMS(error / sigma) over all and over |error| <= 3 px. "before" is
the matcher as it was (``git show 26f8836:mri3d/stereo_match.py``: min_score 0.8, max_ambiguity 0.9, no
second-window or left-right check, sigma = hypot(5.4 sigma_noise, 0.18 px)); "no_shift" the current code without
the shifted-window (depth-edge) check; "after" the current defaults, with the shipped constants and with the
constants fitted on each set in turn. The shifted-window threshold ``max_shift_curvature_px`` is chosen on
Motorcycle alone: the sweep over it is written too (``shift_threshold_sweep_on_motorcycle``).

    python bench/calibrate_matcher.py [--points 1000] [--out bench/results/matcher_calibration.json]
                                      [--figure docs/matcher_calibration.png]
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mri3d.errors import GeometryError  # noqa: E402
from mri3d.measure.rays import MIN_RANGE_M  # noqa: E402
from mri3d.sources.middlebury import read_calib, read_pfm  # noqa: E402
from mri3d.vision import stereo_match  # noqa: E402

MOTORCYCLE = ROOT / "fixtures" / "middlebury" / "motorcycle"
ALOE = ROOT / "fixtures" / "opencv_aloe"
KARLSRUHE_SHARED = ROOT.parent / "shared" / "data" / "karlsruhe_2010_03_09_drive_0023" / "2010_03_09_drive_0023"
KARLSRUHE_FIXTURE = ROOT / "fixtures" / "karlsruhe" / "2010_03_09_drive_0023"
KARLSRUHE_F_PX, KARLSRUHE_B_M = 645.2401, 0.5707   # P1_roi / P2_roi of calib.txt (SOURCE.md)
BEFORE_COMMIT = "26f8836"   # the matcher before issue 10 (part 2), read from git
BEFORE_CONSTANTS = (5.4, 0.18)
NAMES = ("scale", "floor_px")
BLUNDER_PX = 3.0
BLUNDER_SPAN_PX = 100.0    # width of the uniform blunder component of the likelihood fit
MARGIN = 20
SHIFT_SWEEP_PX = (None, 5.0, 4.0, 3.0, 2.5, 2.0)   # max_shift_curvature_px values tried on Motorcycle


# ---- matching at sample pixels ------------------------------------------------------------


def before_matcher():
    """``match_point`` of mri3d/stereo_match.py (its path then) as of BEFORE_COMMIT (git show), loaded as its own module."""
    import importlib.util
    import subprocess
    import tempfile

    source = subprocess.run(["git", "show", f"{BEFORE_COMMIT}:mri3d/stereo_match.py"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp(prefix="mri3d-before-")) / "stereo_match_before.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("stereo_match_before", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module          # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module.match_point


def match_many(left, right, uv: np.ndarray, max_disparity_px: float, matcher) -> dict:
    """matcher at each (u, v); per pixel the disparity, y-parallax, sigma_noise_px (NaN: refused) and reasons."""
    n = len(uv)
    out = {"d": np.full(n, np.nan), "y": np.full(n, np.nan), "sigma_noise": np.full(n, np.nan),
           "disagreement": np.full(n, np.nan), "reasons": {}}
    for k, (u, v) in enumerate(uv):
        try:
            m = matcher(left, right, (float(u), float(v)), max_disparity_px=max_disparity_px)
        except GeometryError as exc:
            key = reason_key(exc.reason)
            out["reasons"][key] = out["reasons"].get(key, 0) + 1
            continue
        out["d"][k], out["y"][k], out["sigma_noise"][k] = m.disparity_px, m.y_parallax_px, m.sigma_noise_px
        out["disagreement"][k] = getattr(m, "disagreement_px", np.nan)   # the matcher before had no such field
    return out


def reason_key(reason: str) -> str:
    for key in ("near a depth edge", "left-right inconsistent", "window sizes disagree", "ambiguous", "weak match",
                "too little texture", "edge of the search range",
                "row band", "not a 2D maximum", "does not converge", "flat along"):
        if key in reason:
            return key
    return reason[:40]


def random_pixels(valid: np.ndarray, n: int, seed: int) -> np.ndarray:
    """(n, 2) integer (u, v) drawn without replacement from the True pixels, MARGIN px from the border."""
    ok = valid.copy()
    ok[:MARGIN], ok[-MARGIN:], ok[:, :MARGIN], ok[:, -MARGIN:] = False, False, False, False
    v, u = np.nonzero(ok)
    pick = np.random.default_rng(seed).choice(len(u), min(n, len(u)), replace=False)
    return np.column_stack([u[pick], v[pick]])


# ---- the data sets ------------------------------------------------------------------------


def motorcycle_set(n: int, seed: int) -> dict:
    left = cv2.imread(str(MOTORCYCLE / "im0.png"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(MOTORCYCLE / "im1.png"), cv2.IMREAD_COLOR)
    gt = read_pfm(MOTORCYCLE / "disp0GT.pfm")
    mask = cv2.imread(str(MOTORCYCLE / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE)
    calib = read_calib(MOTORCYCLE / "calib.txt")
    uv = random_pixels((mask == 255) & np.isfinite(gt), n, seed)
    d_max = calib["cam0"][0, 0] * calib["baseline_m"] / MIN_RANGE_M + calib["doffs"]
    return {"left": left, "right": right, "uv": uv, "truth": gt[uv[:, 1], uv[:, 0]].astype(float),
            "d_max": d_max, "gt_variance": 0.0, "kind": "disparity"}


def aloe_set(n: int, seed: int) -> dict:
    left = cv2.imread(str(ALOE / "aloeL.jpg"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(ALOE / "aloeR.jpg"), cv2.IMREAD_COLOR)
    gt = cv2.imread(str(ALOE / "aloeGT.png"), cv2.IMREAD_GRAYSCALE).astype(float)
    uv = random_pixels(gt > 0, n, seed)
    return {"left": left, "right": right, "uv": uv, "truth": gt[uv[:, 1], uv[:, 0]], "d_max": 255.0,
            "gt_variance": 1.0 / 12.0, "kind": "disparity"}


def synthetic_set(n: int, seed: int, blur_px: float = 0.8, noise: float = 2.0) -> dict:
    """A rendered street pair (1024 x 384, f 700 px, B 0.5 m) with blur, noise and 8-bit quantisation."""
    from tests.synthetic.scene import build_scene

    scene = build_scene(np.array([[-10.0, 0, 0], [60.0, 0, 0]]), ground_up=-1.6, seed=seed)
    size = (1024, 384)
    K = np.array([[700.0, 0, 511.5], [0, 700.0, 191.5], [0, 0, 1]])
    # cam x right (-north), y down, z forward (east); the track runs east along y = 0
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T_left = np.eye(4)
    T_left[:3, :3], T_left[:3, 3] = R, [0.0, 0.3, 0.0]
    T_right = T_left.copy()
    T_right[:3, 3] = T_left[:3, 3] + R[:, 0] * 0.5
    rng = np.random.default_rng(seed)
    images = []
    for T in (T_left, T_right):
        img = cv2.GaussianBlur(scene.render(K, T, size, gray=True).astype(np.float64), (0, 0), blur_px)
        images.append(np.clip(np.round(img + rng.normal(0, noise, img.shape)), 0, 255).astype(np.uint8))
    vv, uu = np.mgrid[0:size[1], 0:size[0]]
    uv_all = random_pixels(np.ones((size[1], size[0]), bool), 4 * n, seed)
    X, idx = scene.hit_points(K, T_left, uv_all.astype(float))
    x_right = (X - T_right[:3, 3]) @ T_right[:3, :3]            # right camera frame
    uv_right = x_right[:, :2] / x_right[:, 2:3] * K[0, 0] + K[:2, 2]
    X_back, _ = scene.hit_points(K, T_right, uv_right)            # visible in the right view: the same point
    visible = (idx >= 0) & (np.linalg.norm(X_back - X, axis=1) < 1e-3 * np.linalg.norm(x_right, axis=1))
    uv = uv_all[visible][:n]
    truth = uv[:, 0] - uv_right[visible][:n, 0]
    return {"left": images[0], "right": images[1], "uv": uv, "truth": truth,
            "d_max": K[0, 0] * 0.5 / MIN_RANGE_M, "gt_variance": 0.0, "kind": "disparity"}


def karlsruhe_set(n: int, seed: int) -> dict:
    folder = KARLSRUHE_SHARED if KARLSRUHE_SHARED.exists() else KARLSRUHE_FIXTURE
    images = folder / "2010_03_09_drive_0023_Images"
    lefts = sorted(images.glob("I1_*.png"))
    return {"pairs": [(p, images / p.name.replace("I1_", "I2_")) for p in lefts], "per_pair": max(n // len(lefts), 5),
            "d_max": KARLSRUHE_F_PX * KARLSRUHE_B_M / MIN_RANGE_M, "seed": seed, "kind": "y_parallax",
            "source": str(folder.relative_to(ROOT.parent))}


def run_disparity_set(data: dict, matcher) -> dict:
    m = match_many(data["left"], data["right"], data["uv"], data["d_max"], matcher)
    m["err"] = m["d"] - data["truth"]
    m["gt_variance"] = data["gt_variance"]
    m["tried"] = len(data["uv"])
    return m


def run_karlsruhe(data: dict, matcher) -> dict:
    rng = np.random.default_rng(data["seed"])
    errs, sig, reasons, tried, answered = [], [], {}, 0, 0
    for left_path, right_path in data["pairs"]:
        left, right = (cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in (left_path, right_path))
        uv = np.column_stack([rng.uniform(40, 1300, data["per_pair"]), rng.uniform(40, 330, data["per_pair"])])
        m = match_many(left, right, uv, data["d_max"], matcher)
        tried += len(uv)
        for key, count in m["reasons"].items():
            reasons[key] = reasons.get(key, 0) + count
        ok = np.isfinite(m["y"])
        answered += int(ok.sum())
        if ok.sum() >= 5:                       # the pair's residual y-parallax: the median of its answers
            errs.append(m["y"][ok] - np.median(m["y"][ok]))
            sig.append(np.column_stack([m["sigma_noise"][ok], m["disagreement"][ok]]))
    err, sn = np.concatenate(errs), np.concatenate(sig)
    return {"err": err, "sigma_noise": sn[:, 0], "disagreement": sn[:, 1], "reasons": reasons, "tried": tried,
            "answered": answered, "gt_variance": 0.0}


# ---- fit and report -----------------------------------------------------------------------


def sigma_model(run: dict, constants, with_gt: bool = True) -> np.ndarray:
    """sigma_px of the run's answers (pixels), plus the GT's own variance when ``with_gt``."""
    ok = np.isfinite(run["err"])
    scale, floor_px = constants
    var = (scale * run["sigma_noise"][ok]) ** 2 + floor_px ** 2
    return np.sqrt(var + (run["gt_variance"] if with_gt else 0.0))


def fit_constants(run: dict) -> tuple[float, float]:
    """(scale, floor_px) by maximum likelihood of a Gaussian + uniform-blunder mixture on this run's answers.

    |error| ~ (1 - eps) N(0, sigma_i^2) + eps U(-BLUNDER_SPAN_PX / 2, +BLUNDER_SPAN_PX / 2), with
    sigma_i = sigma_model (with the GT's variance); eps is fitted along and not shipped
    (blunders are what the refusals are for; their rate is reported separately).
    """
    from scipy.optimize import minimize

    e = run["err"][np.isfinite(run["err"])]

    def nll(p):
        eps = 1.0 / (1.0 + math.exp(-p[2]))
        sig = sigma_model(run, np.exp(p[:2]))
        gauss = np.exp(-0.5 * (e / sig) ** 2) / (math.sqrt(2 * math.pi) * sig)
        return -float(np.sum(np.log((1 - eps) * gauss + eps / BLUNDER_SPAN_PX)))

    best = min((minimize(nll, [math.log(s0), math.log(f0), -3.0], method="Nelder-Mead",
                         options={"xatol": 1e-4, "fatol": 1e-6, "maxiter": 4000})
                for s0 in (2.0, 5.0) for f0 in (0.1, 0.3)), key=lambda r: r.fun)
    return float(math.exp(best.x[0])), float(math.exp(best.x[1]))


def report(run: dict, constants) -> dict:
    ok = np.isfinite(run["err"])
    e = run["err"][ok]
    sig = sigma_model(run, constants)
    z = e / sig
    inlier = np.abs(e) <= BLUNDER_PX
    answered = int(run.get("answered", ok.sum()))
    return {"tried": int(run["tried"]), "answered": answered, "fraction_answered": answered / run["tried"],
            "blunder_rate_over_3px": float(np.mean(~inlier)), "rate_over_1px": float(np.mean(np.abs(e) > 1.0)),
            "coverage_1.96_sigma": float(np.mean(np.abs(z) <= 1.96)),
            "coverage_1.96_sigma_within_3px": float(np.mean(np.abs(z[inlier]) <= 1.96)),
            "coverage_1_sigma": float(np.mean(np.abs(z) <= 1.0)),
            "rms_z": float(np.sqrt(np.mean(z ** 2))), "rms_z_within_3px": float(np.sqrt(np.mean(z[inlier] ** 2))),
            "median_abs_error_px": float(np.median(np.abs(e))),
            "median_sigma_px": float(np.median(sigma_model(run, constants, with_gt=False))),
            "max_abs_error_px": float(np.max(np.abs(e))),
            "refusal_reasons": dict(sorted(run["reasons"].items(), key=lambda kv: -kv[1]))}


def figure(runs: dict, shipped: tuple[float, float], shipped_from: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 5), dpi=100)
    held_out = [k for k in ("aloe", "motorcycle") if k != shipped_from][0]
    for ax, name in zip(axes[:2], (held_out, "synthetic")):
        for state, colour, constants in (("before", "0.6", BEFORE_CONSTANTS), ("after", "tab:blue", shipped)):
            r = runs[state][name]
            ok = np.isfinite(r["err"])
            sig = sigma_model(r, constants)
            rep = report(r, constants)
            ax.scatter(sig, np.maximum(np.abs(r["err"][ok]), 1e-3), s=6, color=colour, alpha=0.6,
                       label=f"{state}: {rep['answered']}/{rep['tried']} answered, coverage "
                             f"{rep['coverage_1.96_sigma']:.1%}, blunders {rep['blunder_rate_over_3px']:.1%}")
        grid = np.geomspace(0.05, 5, 50)
        ax.plot(grid, 1.96 * grid, "k--", lw=1, label="|error| = 1.96 sigma")
        ax.axhline(BLUNDER_PX, color="tab:red", lw=0.8, ls=":", label="blunder: 3 px")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("sigma_px (Aloe: with the GT's 1/12 px^2 rounding)")
        ax.set_ylabel("|disparity error| against GT (px)")
        ax.set_title(f"{name} (held out; constants fitted on {shipped_from})")
        ax.legend(fontsize=7, loc="upper left")
    ax = axes[2]
    k = np.linspace(0, 4, 200)
    from scipy.stats import norm

    ax.plot(k, 2 * norm.cdf(k) - 1, "k", lw=2, label="normal")
    styles = {"motorcycle": "tab:blue", "aloe": "tab:orange", "synthetic": "tab:green", "karlsruhe_y": "tab:purple"}
    for name, colour in styles.items():
        for state, ls, constants in (("before", ":", BEFORE_CONSTANTS), ("after", "-", shipped)):
            r = runs[state][name]
            ok = np.isfinite(r["err"])
            z = np.abs(r["err"][ok]) / sigma_model(r, constants)
            ax.plot(k, [(z <= x).mean() for x in k], color=colour, ls=ls, label=f"{name} {state}")
    ax.axvline(1.96, color="k", lw=0.5)
    ax.axhline(0.95, color="k", lw=0.5)
    ax.set_xlabel("k")
    ax.set_ylabel("fraction of answers with |error| <= k sigma_px")
    ax.set_title(f"coverage (after: constants fitted on {shipped_from})")
    ax.legend(fontsize=7, loc="lower right", ncol=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1000, help="pixels per data set")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--ship", default="motorcycle", choices=("motorcycle", "aloe"),
                        help="the fit set whose constants are shipped")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "matcher_calibration.json"))
    parser.add_argument("--figure", default=str(ROOT / "docs" / "matcher_calibration.png"))
    args = parser.parse_args()
    t0 = time.perf_counter()
    sets = {"motorcycle": motorcycle_set(args.points, args.seed), "aloe": aloe_set(args.points, args.seed),
            "synthetic": synthetic_set(args.points // 2, args.seed)}
    kar = karlsruhe_set(args.points, args.seed)
    runs = {}
    no_shift = functools.partial(stereo_match.match_point, max_shift_curvature_px=None)
    for state, matcher in (("before", before_matcher()), ("no_shift", no_shift), ("after", stereo_match.match_point)):
        runs[state] = {name: run_disparity_set(data, matcher) for name, data in sets.items()}
        runs[state]["karlsruhe_y"] = run_karlsruhe(kar, matcher)
        print(f"[calibrate] {state} matched in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    fits = {name: fit_constants(runs["after"][name]) for name in ("motorcycle", "aloe")}
    shipped = (stereo_match.SIGMA_SCALE, stereo_match.SIGMA_FLOOR_PX)
    # The shifted-window threshold, chosen on the fit set (Motorcycle) alone: the sweep behind the choice.
    sweep = {}
    for tau in SHIFT_SWEEP_PX:
        if tau == stereo_match.MAX_SHIFT_CURVATURE_PX:
            r = runs["after"]["motorcycle"]
        else:
            r = run_disparity_set(sets["motorcycle"], functools.partial(stereo_match.match_point,
                                                                        max_shift_curvature_px=tau))
        rep = report(r, shipped)
        sweep[str(tau)] = {k: rep[k] for k in ("answered", "fraction_answered", "blunder_rate_over_3px",
                                               "rate_over_1px", "coverage_1.96_sigma", "max_abs_error_px")}
    print(f"[calibrate] threshold sweep done in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    result = {
        "what": __doc__.split("\n\n")[0],
        "points_per_set": args.points, "seed": args.seed, "karlsruhe_source": kar["source"],
        "stereo_match_sha256": hashlib.sha256((ROOT / "mri3d" / "vision" / "stereo_match.py").read_bytes()).hexdigest(),
        "before": {"matcher": f"mri3d/stereo_match.py at git {BEFORE_COMMIT} (min_score 0.8, max_ambiguity 0.9, "
                              "no second-window or left-right check)", "constants": dict(zip(NAMES, BEFORE_CONSTANTS)),
                   "report": {name: report(r, BEFORE_CONSTANTS) for name, r in runs["before"].items()}},
        "no_shift": {"matcher": "the current mri3d/vision/stereo_match.py with max_shift_curvature_px=None (the second "
                                "window and back-match of issue 10 part 2, no shifted windows)",
                     "report": {name: report(r, shipped) for name, r in runs["no_shift"].items()}},
        "shift_threshold_sweep_on_motorcycle": {"what": "max_shift_curvature_px (None: no shifted windows) on the fit "
                                                        "set only, shipped sigma constants",
                                                "shipped": stereo_match.MAX_SHIFT_CURVATURE_PX, "runs": sweep},
        "after": {"config": {"min_score": stereo_match.MIN_SCORE, "max_ambiguity": stereo_match.MAX_AMBIGUITY,
                             "check_window_px": stereo_match.CHECK_WINDOW_PX,
                             "max_lr_diff_px": stereo_match.MAX_LR_DIFF_PX, "min_texture": stereo_match.MIN_TEXTURE,
                             "shift_window_px": stereo_match.SHIFT_WINDOW_PX, "shift_px": stereo_match.SHIFT_PX,
                             "max_shift_curvature_px": stereo_match.MAX_SHIFT_CURVATURE_PX},
                  "shipped_constants": {**dict(zip(NAMES, shipped)), "fitted_on": args.ship},
                  "report_shipped": {name: report(r, shipped) for name, r in runs["after"].items()},
                  "fits": {f"fit_{a}": {"constants": dict(zip(NAMES, fits[a])),
                                        "report": {name: report(r, fits[a]) for name, r in runs["after"].items()}}
                           for a in fits}},
        "seconds": time.perf_counter() - t0,
    }
    if any(not math.isclose(x, y, rel_tol=0.05, abs_tol=0.01) for x, y in zip(shipped, fits[args.ship])):
        print(f"[calibrate] NOTE: shipped constants {shipped} differ from the {args.ship} fit "
              f"{tuple(round(x, 3) for x in fits[args.ship])}: update stereo_match.py", file=sys.stderr)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    figure(runs, shipped, args.ship, Path(args.figure))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
