"""Area-based matching of one point along the epipolar line of a rectified pair.

A surveyor's measurement tool, not dense stereo: given a pixel of the left
rectified image, :func:`match_point` finds its conjugate in the right
rectified image with a match score, an ambiguity figure and a predicted
1-sigma of the position along the epipolar line, or refuses the match
(:class:`~mri3d.errors.GeometryError`, ``field="uv_left_rect"``) with the
reason and the numbers. Unusable arguments raise
:class:`~mri3d.errors.InputError`.

Pixels are (u, v) = (column, row) of the *rectified* images (see
:mod:`mri3d.vision.rectification`), the centre of the top-left pixel at (0, 0).
Disparity is ``u_left - u_right`` and the vertical (y-) parallax
``v_left - v_right``, both in rectified pixels.

Method
------
1. Template: the ``window_px`` x ``window_px`` window of the left image centred
   on the pixel nearest to ``uv_left_rect``, in grey (colour images are
   taken in OpenCV's BGR/BGRA order). A fractional part of ``uv_left_rect``
   is carried over to the right point unchanged (locally constant
   disparity), so the template is never resampled.
2. Similarity: Gaussian-weighted normalised cross-correlation,
   ``cv2.matchTemplate(..., TM_CCOEFF_NORMED, mask=m)`` with
   ``m = exp(-r^2 / (4 s^2))``. OpenCV weights the products by ``m^2`` (a
   Gaussian of sigma ``s = weight_sigma_px``, default ``window_px / 4``) and
   the means by ``m``; the score stays in [-1, 1] and invariant to gain and
   offset. Against a flat (e.g. saturated) right window OpenCV returns NaN,
   inf or huge finite values; such samples count as -1 (no match), in every
   search below. The weights tie the match to the window centre: at 711 random
   non-occluded pixels of the Middlebury Motorcycle pair they cut the median
   disparity error of the accepted matches from 0.20 to 0.14 px and the share
   more than 1 px off from 11 % to 7 % (``weight_sigma_px=0`` gives the
   plain, unweighted ``TM_CCOEFF_NORMED``). It is computed by :class:`WeightedSums` from separable
   window sums and one plain correlation per template (the same values, to 2e-6), over the search
   strips or, with a pair's :class:`PairSums`, over whole images made once.
3. Search strip: right-image rows ``v +- band_px`` and the columns of the
   integer disparities in ``[min_disparity_px, max_disparity_px]`` (default:
   up to the left border), clipped to where the window fits.
4. Subpixel: the 2D quadratic through the 3 x 3 NCC samples around the best
   one (central differences: gradient g, Hessian H), vertex at
   ``-H^-1 g``; unlike two separate parabolas it is right for obliquely
   oriented texture, where u and v of the peak are coupled. Then up to
   ``REFINE_ITERATIONS`` Newton steps on NCC samples 0.5 px apart around the
   current estimate, the right window resampled by cubic B-spline at exact
   coordinates. This removes the parabola's "pixel locking" (errors up to
   0.08-0.14 px on noise-free shifted textures without it, about 0.03 px at
   most with it). ``cv2.remap`` is not used there because it quantises positions to
   1/32 px. With a single search row (``band_px=0``) everything is 1D along
   u and the y-parallax is 0 by construction.

Refusals (``GeometryError``)
----------------------------
The window is not inside the left image, or the search strip has no room in
the right image; too little texture (weighted grey-level std of the template
below ``min_texture``); the peak lies on the edge of the search range
(disparity limit or image border: the match may lie outside it). Candidates
are the rows strictly inside the ``+-band_px`` band; a peak whose neighbour
on the band's edge row is higher is refused (linear texture or a pair not
rectified that well). Then, in this order:

- weak match: peak score below ``min_score``;
- window sizes disagree: the centre ``check_window_px`` x ``check_window_px``
  part of the template (same relative Gaussian weight), searched over the same
  strip, has its best match more than 1 px (u or v) from the main window's. A
  window straddling a depth edge is pulled to the stronger texture's
  disparity; a smaller window sees less of the other surface;
- ambiguous match: ``second_score / score`` above ``max_ambiguity``
  (repetitive texture), the second peak being the best outside the peak's lobe;
- left-right inconsistent: the right window at the (integer) match, searched
  back along the left image's row over the same disparity range, lands more
  than ``max_lr_diff_px`` from the forward disparity (an occlusion, or a left
  point that only looks like the right one: its own conjugate is hidden);
- near a depth edge (shifted windows, Fusiello, Roberto & Trucco 1997,
  "Efficient stereo with multiple windowing", CVPR; Kang, Szeliski & Chai
  2001, "Handling occlusions in dense multi-view stereo", CVPR):
  ``shift_window_px`` x ``shift_window_px`` windows (default 9, same relative
  Gaussian weight) centred ``shift_px`` (4) px from the pixel, both ways along
  u, v and the two diagonals, the pixel still inside each, are matched over
  the same strip. On a smooth surface, slanted or not, two opposite windows'
  disparities d+ and d- and the match's d0 lie on a line: d+ + d- - 2 d0 ~ 0.
  Near a depth edge the windows that reach across it find the other surface
  and those that stay on one side find that side's disparity, so the second
  difference is about the disparity step. A line whose two windows both
  determine their own disparity (textured, peak >= ``min_score``, not on the
  range or band edge, not ambiguous; otherwise the line abstains) and whose
  |second difference| exceeds ``max_shift_curvature_px`` (3 px) refuses the
  match: the windows around the pixel do not determine its disparity. This
  is what catches "fattening": a background pixel within ~4 px of a strongly
  textured foreground, whose centred windows (15 x 15 and 9 x 9) and
  back-match all agree on the foreground's disparity. It refuses correct
  pixels next to depth edges too (on either side: windows alone cannot tell
  which side the pixel is on);
- the peak is not a proper 2D maximum (H not negative definite, or the fit
  leaves the 3 x 3 cell: a linear feature whose position along itself is
  undetermined), or the subpixel refinement does not converge.

The consistency checks are what allow the looser ``min_score`` (0.7, was
0.8), ``max_ambiguity`` (0.97, was 0.9) and ``min_texture`` (2, was 4)
defaults. Measured by bench/calibrate_matcher.py at 1000 seeded random
pixels each (results in bench/results/matcher_calibration.json), before the
consistency checks (git 26f8836) -> second window and back-match -> and the
shifted windows (now): Middlebury Motorcycle answered 49 % -> 65 % -> 60 %,
blunders (> 3 px) 3.3 % -> 2.8 % -> 1.2 % of the answers, > 1 px 7.6 % ->
7.2 % -> 4.8 %; Middlebury Aloe (held out) 52 % -> 62 % -> 57 %, blunders
1.0 % -> 0.3 % -> 0; the real Karlsruhe drive (held out) 36 % -> 42 % ->
36 %. ``max_shift_curvature_px`` was chosen on Motorcycle alone (the sweep
is in the results: 5, 4, 3, 2.5, 2 px give blunder rates 1.8, 1.6, 1.2,
1.2, 1.0 % at 61.5, 61.2, 59.8, 59.2, 58.1 % answered; 3 px is the last
step that pays). What still passes: a pixel 0-1 px from the edge, where
every window that contains the pixel also contains the foreground's
intensity edge and all of them agree on the foreground (Motorcycle (564,
227), 31.6 px off); a pixel whose background-side window is too weak to
speak (abstains); thin structures narrower than the shift. 
``Match.disagreement_px`` (the larger of the second window's and the
back-match's disparity differences, integer peak + parabola) and
``Match.shift_curvature_px`` (the largest |second difference| of the
shifted windows) flag the borderline cases; they do not enter
``sigma_px``.

Precision: ``Match.sigma_px``
-----------------------------
The standard result for the precision of digital correlation and least
squares matching under white noise (Forstner, W., 1982: "On the geometric
precision of digital correlation", International Archives of Photogrammetry
24(3), 176-189; Ackermann, F., 1984: "Digital image correlation: performance
and potential application in photogrammetry", Photogrammetric Record 11(64),
429-439) is

    sigma_u^2 = sigma_n^2 / (N var(g_u)) = (1/N) ((1 - rho) / rho) var(g) / var(g_u)

for N pixels, signal g with derivative g_u and correlation coefficient rho
(signal-to-noise ratio^2 = rho / (1 - rho)). Near its peak the NCC surface is
rho (1 - 1/2 d' C d) with C = cov(grad g) / var(g), so its measured Hessian
is H = -rho C. With the noise in *both* images (twice the variance in their
difference), the Gaussian weights (N -> N_eff = (sum w)^2 / sum w^2) and u
marginalised over v, in the measured quantities:

    sigma_noise_px^2 = 2 (1 - rho) / N_eff * [(-H)^-1]_uu

(``Match.sigma_noise_px``; rho and H from the refined peak). On synthetic
pairs (a band-limited random texture, an exact subpixel shift, independent
white noise in both images) the RMS of error / sigma_noise_px is 1.05-1.25.

Real pairs are not white-noise copies of each other: slanted surfaces distort
the window, depth edges cut it, exposure and resampling differ, and these
errors are correlated over the window, so the white-noise figure is several
times too optimistic. The reported sigma is

    sigma_px = sqrt((SIGMA_SCALE * sigma_noise_px)^2 + SIGMA_FLOOR_PX^2)

with both constants fitted out of sample by bench/calibrate_matcher.py:
maximum likelihood of a Gaussian of this sigma plus a uniform blunder
component, on 1000 seeded random non-occluded pixels of the Middlebury 2014
Motorcycle pair (quarter size; search range of a point 1 m away, as the
measurement service uses), and reported on the pairs not used to fit
(fitted before the shifted windows; refitted with them the same way: 5.85,
0.102 px, within 3 %, so left as they are). On Middlebury 2006 Aloe (full
size, integer GT: its rounding, 1/12 px^2, added to sigma^2) 96.0 % of the
answers are within 1.96 sigma_px and the RMS of error / sigma is 1.02 for
|error| <= 3 px; the reverse fit (on Aloe: 4.2, 0.26 px) gives 92.3 % on
Motorcycle, whose remaining 1.2 % blunders and 3.7 % 1-3 px errors at depth
edges no sigma model of the match itself predicts (in-sample 90.3 %, 88.8 %
without the shifted windows). On rendered street scenes with blur and noise
sigma_px is conservative (99.7 % within 1.96 sigma, RMS 0.42); on the real
Karlsruhe drive the y-parallax about each pair's median, with sigma_px as
its sigma, gives 97.2 %. ``sigma_px`` describes correct matches; blunders
are what the refusals are for. Treat the constants as a calibration to be
redone for a very different camera.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from mri3d.errors import GeometryError, InputError

MIN_TEXTURE = 2.0
"""Default minimum weighted grey-level std of the template (grey levels of the image, e.g. 8-bit)."""

SIGMA_SCALE = 6.0
"""Factor on the white-noise precision for real pairs (bench/calibrate_matcher.py, fitted on Motorcycle)."""

SIGMA_FLOOR_PX = 0.10
"""Floor of the match precision for real pairs, pixels (bench/calibrate_matcher.py, fitted on Motorcycle)."""

MIN_SCORE = 0.7
"""Default minimum NCC of the peak (the consistency checks guard what a lower score lets through)."""

MAX_AMBIGUITY = 0.97
"""Default largest ratio of the second-best to the best NCC peak along the line (repetitive texture)."""

CHECK_WINDOW_PX = 9
"""Default side of the second, smaller window whose match must agree with the main window's (pixels)."""

MAX_LR_DIFF_PX = 1.0
"""Default largest difference of the right-to-left back-match's disparity from the match's (pixels)."""

SHIFT_WINDOW_PX = 9
"""Default side of the shifted windows of the depth-edge check (pixels; odd)."""

SHIFT_PX = 4
"""Default shift of the shifted windows' centres from the pixel, pixels (the pixel stays inside each window)."""

MAX_SHIFT_CURVATURE_PX = 3.0
"""Default largest second difference of the shifted windows' disparities across the pixel (pixels; chosen on
Motorcycle by bench/calibrate_matcher.py)."""

REFINE_ITERATIONS = 5
"""At most this many Newton steps of the subpixel peak on resampled right windows (0: none)."""

REFINE_SPACING_PX = 0.5
"""Spacing of the 3 x 3 NCC samples of the refinement, pixels."""

FIELD = "uv_left_rect"


@dataclass(frozen=True)
class Match:
    """A conjugate point found in the right rectified image (pixels of the rectified frame)."""

    uv_right_rect: np.ndarray   # (2,) subpixel, rectified frame
    disparity_px: float         # u_left - u_right (rectified)
    y_parallax_px: float        # v_left - v_right (rectified): the vertical parallax measured by the match
    score: float                # NCC at the (subpixel) peak, in [-1, 1]
    second_score: float         # best NCC outside the peak's lobe (ambiguity), integer positions; -1 if none
    sigma_px: float             # predicted 1-sigma of the match position along the epipolar line (pixels)
    sigma_noise_px: float = float("nan")  # the white-noise (Forstner) part alone, before SIGMA_SCALE and the floor
    disagreement_px: float = 0.0  # largest |disparity difference| of the second window and the back-match (pixels)
    shift_curvature_px: float = 0.0  # largest |second difference| of the shifted windows' disparities (pixels)


# ---- input checks -------------------------------------------------------------------------


def _check_image(image, field: str) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise InputError("must be a numpy image array", field)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        raise InputError(f"must be (H, W) grey or (H, W, 1|3|4) colour, not shape {image.shape}", field)
    if image.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        raise InputError(f"must be uint8, uint16, float32 or float64, not {image.dtype}", field)
    if image.shape[0] < 3 or image.shape[1] < 3:
        raise InputError(f"is too small ({image.shape[1]} x {image.shape[0]} px)", field)
    return image


def _finite_number(x, field: str) -> float:
    try:
        x = float(x)
    except (TypeError, ValueError):
        raise InputError("must be a number", field) from None
    if not math.isfinite(x):
        raise InputError("must be finite", field)
    return x


def _check_int(x, field: str, lo: int) -> int:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < lo:
        raise InputError(f"must be an integer >= {lo}", field)
    return int(x)


def _gray(patch: np.ndarray) -> np.ndarray:
    """float32 grey copy of an image region."""
    if patch.ndim == 3:
        if patch.shape[2] == 1:
            patch = patch[:, :, 0]
        else:
            code = cv2.COLOR_BGR2GRAY if patch.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            patch = cv2.cvtColor(np.ascontiguousarray(patch).astype(np.float32), code)
    return np.ascontiguousarray(patch, dtype=np.float32)


@functools.lru_cache(maxsize=64)
def gaussian_mask(window_px: int, weight_sigma_px: float) -> np.ndarray | None:
    """The matchTemplate mask whose square is a Gaussian of sigma ``weight_sigma_px`` (None: unweighted).

    Computed once per (size, sigma) and shared: the array is read-only.
    """
    if weight_sigma_px == 0:
        return None
    r = np.arange(window_px, dtype=np.float64) - window_px // 2
    m = np.exp(-(r[:, None] ** 2 + r[None, :] ** 2) / (4.0 * weight_sigma_px ** 2)).astype(np.float32)
    m.setflags(write=False)
    return m


@functools.lru_cache(maxsize=64)
def gaussian_factor(window_px: int, weight_sigma_px: float) -> np.ndarray:
    """(window_px,) float64 ``e`` with ``gaussian_mask(window_px, weight_sigma_px) == outer(e, e)`` (ones: unweighted).

    The mask is separable, which is what makes :class:`WeightedSums` cheap. Read-only.
    """
    r = np.arange(window_px, dtype=np.float64) - window_px // 2
    e = np.ones(window_px) if weight_sigma_px == 0 else np.exp(-r ** 2 / (4.0 * weight_sigma_px ** 2))
    e.setflags(write=False)
    return e


DIRECT_CORRELATION_MAX_HW = 5
"""Windows up to 11 x 11 px are correlated with ``cv2.filter2D`` (direct, about twice as fast as matchTemplate
there; OpenCV switches float32 filter2D to DFTs at 130 kernel pixels, 13 x 13), larger ones with
``cv2.matchTemplate``: the same sums, in float32."""

FLAT_WINDOW_VARIANCE = 1e-10
"""A window whose weighted variance is below this times (grey-level range of its region)^2 is flat: no match."""


class WeightedSums:
    """The template-independent part of the masked NCC over one region of an image, for one window size.

    Computes what ``cv2.matchTemplate(region, template, TM_CCOEFF_NORMED, mask=gaussian_mask(...))`` computes
    (products weighted by ``W = mask**2``, means by ``mask``; :func:`_weighted_ncc_of_patches` is the float64
    reference), for every template matched in the region, with far less work: the mask is separable
    (``outer(e, e)``), so the window means ``b`` and the window sums ``sum W (P - b)^2`` come from three
    separable float64 filters, computed once per region and shared by every template searched in it (the
    shifted windows of the depth-edge check, the second window, or every point of a pair when the region is
    the whole image, :class:`PairSums`); a template then costs one plain correlation of ``W (T - a)``
    (``filter2D`` or ``TM_CCORR``, :data:`DIRECT_CORRELATION_MAX_HW`). The region's grey levels are offset by
    their mean first (NCC does not change), which keeps the float32
    correlation and the sums well away from cancellation; ``b`` and the sums are kept in float32
    after the float64 computation. Agreement on Motorcycle: within 2e-6 of the float64 reference, where OpenCV's
    own masked matchTemplate (float32 DFTs) is up to 2.6e-4 off it (tests/vision/test_stereo_match.py).

    Window centres are image pixels: ``rows`` = (rmin, rmax) and ``cols`` = (cmin, cmax), inclusive (None:
    every centre where the window fits); the region read is ``image[rmin - hw:rmax + hw + 1, cmin - hw:cmax +
    hw + 1]``. A window flatter than ``FLAT_WINDOW_VARIANCE`` (e.g. saturated) scores -1, as OpenCV's NaN/inf
    answers do in ``_valid_ncc``.
    """

    def __init__(self, image: np.ndarray, rows: tuple[int, int] | None, cols: tuple[int, int] | None,
                 window_px: int, weight_sigma_px: float, field: str = "right_rect"):
        self.hw = hw = window_px // 2
        rows = (hw, image.shape[0] - 1 - hw) if rows is None else rows
        cols = (hw, image.shape[1] - 1 - hw) if cols is None else cols
        self.rows, self.cols = rows, cols
        region = _gray(image[rows[0] - hw:rows[1] + hw + 1, cols[0] - hw:cols[1] + hw + 1]).astype(np.float64)
        if not np.all(np.isfinite(region)):
            raise InputError("has non-finite values in the search strip", field)
        region -= region.mean()
        self.region32 = region.astype(np.float32)
        e = gaussian_factor(window_px, weight_sigma_px)
        self.W = np.outer(e * e, e * e)
        self.M = np.outer(e, e) / (float(e.sum()) ** 2)                     # normalised: the weighted mean's
        self._W_flat, self._M_flat = self.W.ravel(), self.M.ravel()
        sum_m, sum_w = float(e.sum()) ** 2, float((e * e).sum()) ** 2
        n_r, n_c = rows[1] - rows[0] + 1, cols[1] - cols[0] + 1

        def box(values: np.ndarray, k: np.ndarray) -> np.ndarray:
            out = cv2.sepFilter2D(values, cv2.CV_64F, k, k, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT)
            return out[:n_r, :n_c]

        b = box(region, e) / sum_m                                          # mask-weighted window means
        q2 = box(region * region, e * e) - 2.0 * b * box(region, e * e) + b ** 2 * sum_w   # sum W (P - b)^2
        span = float(np.abs(region).max()) if region.size else 0.0
        q2[q2 <= FLAT_WINDOW_VARIANCE * sum_w * (span * span + 1e-300)] = np.nan   # flat: scores -1
        self.b, self.inv_q = b.astype(np.float32), (1.0 / np.sqrt(q2)).astype(np.float32)

    def memory_bytes(self) -> int:
        return self.region32.nbytes + self.b.nbytes + self.inv_q.nbytes

    def ncc(self, template: np.ndarray, rows: tuple[int, int], cols: tuple[int, int]) -> np.ndarray:
        """float64 NCC of ``template`` (float32 grey, window_px square) at the centres ``rows`` x ``cols``
        (inclusive, inside the region), invalid samples -1, as ``_valid_ncc(cv2.matchTemplate(...))``."""
        hw = self.hw
        i0, i1 = rows[0] - self.rows[0], rows[1] - self.rows[0] + 1
        j0, j1 = cols[0] - self.cols[0], cols[1] - self.cols[0] + 1
        T = template.astype(np.float64).ravel()
        t = T - float(self._M_flat @ T)
        wt = self._W_flat * t
        region, kernel = self.region32[i0:i1 + 2 * hw, j0:j1 + 2 * hw], wt.astype(np.float32).reshape(self.W.shape)
        if hw <= DIRECT_CORRELATION_MAX_HW:    # OpenCV filters small kernels directly, matchTemplate goes through DFTs
            c = cv2.filter2D(region, cv2.CV_32F, kernel, anchor=(hw, hw),
                             borderType=cv2.BORDER_CONSTANT)[hw:-hw, hw:-hw]
        else:
            c = cv2.matchTemplate(region, kernel, cv2.TM_CCORR)
        t2 = float(wt @ t)                                                  # sum W (T - a)^2
        # No errstate needed: NaN (flat windows) propagates silently and |c| <= sqrt(t2 q2) cannot overflow.
        c -= self.b[i0:i1, j0:j1] * np.float32(wt.sum())                      # sum W (T - a)(P - b)
        c *= self.inv_q[i0:i1, j0:j1]
        c *= np.float32(1.0 / math.sqrt(t2) if t2 > 0 else np.nan)
        ncc = c.astype(np.float64)
        ncc[~(np.abs(ncc) <= 1.0 + 1e-4)] = -1.0
        np.minimum(ncc, 1.0, out=ncc)
        return np.maximum(ncc, -1.0, out=ncc)


class PairSums:
    """:class:`WeightedSums` of a whole rectified pair for :func:`match_point`'s default windows.

    Made once per pair (a server keeps it with the rectified images, ``mri3d.measure.cache``), it turns
    each of a match's dozen searches into one small correlation. The right image's sums for the main window
    and for the small windows (second window, shifted windows), the left image's for the main window (the
    back-match). About 12 bytes a pixel per image and window size (float32 grey, means and sums), and 8 bytes
    a pixel for the right image's cubic B-spline coefficients (the subpixel refinement's resampler).
    """

    def __init__(self, left_rect: np.ndarray, right_rect: np.ndarray, window_px: int = 15,
                 small_window_px: int = CHECK_WINDOW_PX, weight_sigma_px: float | None = None):
        self.left_rect, self.right_rect = left_rect, right_rect
        ratio = 0.25 if weight_sigma_px is None else weight_sigma_px / window_px
        self.window_px, self.ratio = window_px, ratio
        self.right = {size: WeightedSums(right_rect, None, None, size, ratio * size)
                      for size in {window_px, small_window_px}}
        self.left = {window_px: WeightedSums(left_rect, None, None, window_px, ratio * window_px, field="left_rect")}
        self.right_spline = _Resampler.whole_image(right_rect)

    def get(self, side: str, size: int, weight_sigma_px: float) -> WeightedSums | None:
        """The sums of ``side`` ('left', 'right') for ``size`` windows of Gaussian sigma ``weight_sigma_px``, or None."""
        if not math.isclose(weight_sigma_px, self.ratio * size, rel_tol=1e-12, abs_tol=1e-12):
            return None
        return (self.left if side == "left" else self.right).get(size)

    def memory_bytes(self) -> int:
        return (sum(ws.memory_bytes() for ws in (*self.right.values(), *self.left.values()))
                + self.right_spline.coeffs.nbytes)


# ---- the match ----------------------------------------------------------------------------


def match_point(left_rect, right_rect, uv_left_rect, window_px=15, min_disparity_px=0.0, max_disparity_px=None,
                band_px=2, min_score=MIN_SCORE, max_ambiguity=MAX_AMBIGUITY, min_texture=MIN_TEXTURE,
                weight_sigma_px=None, check_window_px=CHECK_WINDOW_PX, max_lr_diff_px=MAX_LR_DIFF_PX,
                shift_window_px=SHIFT_WINDOW_PX, shift_px=SHIFT_PX,
                max_shift_curvature_px=MAX_SHIFT_CURVATURE_PX, sums: PairSums | None = None) -> Match:
    """Find the conjugate of the left rectified pixel ``uv_left_rect`` (u, v) in the right rectified image.

    ``window_px``: odd side of the correlation window. Disparities searched:
    ``min_disparity_px .. max_disparity_px`` (``None``: up to the image border),
    rows ``v +- band_px``. ``min_score`` (NCC), ``max_ambiguity`` (second /
    best score) and ``min_texture`` (weighted grey-level std of the template,
    in the image's grey levels) are the refusal thresholds;
    ``weight_sigma_px`` the Gaussian weight's sigma (``None``: window/4,
    ``0``: unweighted). ``check_window_px``: odd side of the second, smaller
    window whose best match must agree with the main one within 1 px
    (``None``: no check). ``max_lr_diff_px``: largest disparity difference,
    pixels, between the match and its right-to-left back-match (``None``: no
    check). ``shift_window_px`` x ``shift_window_px`` windows whose centres are
    shifted by ``shift_px`` (u, v and diagonals, both ways) from the pixel are
    matched too; the second difference of their disparities across the pixel
    must stay within ``max_shift_curvature_px`` (``None``: no check). See the
    module docstring for the method, the refusals and ``sigma_px``. ``sums``: the pair's
    :class:`PairSums` (made from these two image arrays), which makes the match several times cheaper and
    does not change it (None: computed over the search strips).

    Raises ``InputError`` for unusable arguments and ``GeometryError`` for a
    match that cannot be trusted.
    """
    left = _check_image(left_rect, "left_rect")
    right = _check_image(right_rect, "right_rect")
    if sums is not None and (sums.left_rect is not left or sums.right_rect is not right):
        raise InputError("were computed for other images than left_rect and right_rect", "sums")
    try:
        uv = np.asarray(uv_left_rect, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError("must be a pixel (u, v)", FIELD) from None
    if uv.shape != (2,) or not np.all(np.isfinite(uv)):
        raise InputError("must be a finite pixel (u, v)", FIELD)
    u, v = float(uv[0]), float(uv[1])
    hL, wL = left.shape[:2]
    hR, wR = right.shape[:2]
    window_px = _check_int(window_px, "window_px", 3)
    if window_px % 2 == 0:
        raise InputError("must be odd", "window_px")
    band_px = _check_int(band_px, "band_px", 0)
    dmin = _finite_number(min_disparity_px, "min_disparity_px")
    dmax = None if max_disparity_px is None else _finite_number(max_disparity_px, "max_disparity_px")
    if dmax is not None and dmax < dmin:
        raise InputError(f"must be >= min_disparity_px ({dmin:g})", "max_disparity_px")
    min_score = _finite_number(min_score, "min_score")
    if not 0 < min_score <= 1:
        raise InputError("must be in (0, 1]", "min_score")
    max_ambiguity = _finite_number(max_ambiguity, "max_ambiguity")
    if not 0 < max_ambiguity <= 1:
        raise InputError("must be in (0, 1]", "max_ambiguity")
    min_texture = _finite_number(min_texture, "min_texture")
    if min_texture < 0:
        raise InputError("must be >= 0", "min_texture")
    if check_window_px is not None:
        check_window_px = _check_int(check_window_px, "check_window_px", 3)
        if check_window_px % 2 == 0 or check_window_px >= window_px:
            raise InputError(f"must be odd and smaller than window_px ({window_px})", "check_window_px")
    if max_lr_diff_px is not None:
        max_lr_diff_px = _finite_number(max_lr_diff_px, "max_lr_diff_px")
        if max_lr_diff_px <= 0:
            raise InputError("must be > 0 (None: no left-right check)", "max_lr_diff_px")
    if max_shift_curvature_px is not None:
        max_shift_curvature_px = _finite_number(max_shift_curvature_px, "max_shift_curvature_px")
        if max_shift_curvature_px <= 0:
            raise InputError("must be > 0 (None: no shifted-window check)", "max_shift_curvature_px")
        shift_window_px = _check_int(shift_window_px, "shift_window_px", 3)
        if shift_window_px % 2 == 0:
            raise InputError("must be odd", "shift_window_px")
        shift_px = _check_int(shift_px, "shift_px", 1)
        if shift_px > shift_window_px // 2:
            raise InputError(f"must be <= {shift_window_px // 2} (half the shifted window: the pixel stays inside it)",
                             "shift_px")
    if weight_sigma_px is None:
        weight_sigma_px = window_px / 4.0
    weight_sigma_px = _finite_number(weight_sigma_px, "weight_sigma_px")
    if weight_sigma_px < 0:
        raise InputError("must be >= 0 (0: unweighted)", "weight_sigma_px")

    hw = window_px // 2
    u0, v0 = math.floor(u + 0.5), math.floor(v + 0.5)
    if not (-0.5 <= u < wL - 0.5 and -0.5 <= v < hL - 0.5):  # e.g. a raw pixel cut off by the rectification
        raise GeometryError(f"({u:.2f}, {v:.2f}) is outside the {wL} x {hL} left image", FIELD)
    if u0 - hw < 0 or u0 + hw > wL - 1 or v0 - hw < 0 or v0 + hw > hL - 1:
        raise GeometryError(f"the {window_px} x {window_px} px window around ({u:.1f}, {v:.1f}) is not inside "
                            f"the {wL} x {hL} left image", FIELD)
    template = _gray(left[v0 - hw:v0 + hw + 1, u0 - hw:u0 + hw + 1])
    if not np.all(np.isfinite(template)):
        raise InputError("has non-finite values in the window", "left_rect")
    mask = gaussian_mask(window_px, weight_sigma_px)
    w = np.ones_like(template) if mask is None else mask.astype(np.float32) ** 2
    w_mean = float((w * template).sum() / w.sum())
    texture = float(np.sqrt((w * (template - w_mean) ** 2).sum() / w.sum()))
    if texture < min_texture:
        raise GeometryError(f"too little texture: the window's grey-level std is {texture:.2f} < min_texture "
                            f"{min_texture:g}", FIELD)

    # Search strip: right-window centres (c, r), disparity d = u0 - c.
    d_lo = math.ceil(dmin - 1e-9)
    d_hi = math.floor(dmax + 1e-9) if dmax is not None else u0 - hw
    cmin, cmax = max(u0 - d_hi, hw), min(u0 - d_lo, wR - 1 - hw)
    rmin, rmax = max(v0 - band_px, hw), min(v0 + band_px, hR - 1 - hw)
    if rmin > rmax or v0 < rmin or v0 > rmax:
        raise GeometryError(f"the window at row {v0} does not fit in the {wR} x {hR} right image", FIELD)
    if cmax - cmin < 2:
        raise GeometryError(f"the disparity range [{dmin:g}, {'border' if dmax is None else f'{dmax:g}'}] px leaves "
                            f"{max(cmax - cmin + 1, 0)} window positions inside the right image (3 needed)", FIELD)
    main_sums = (sums and sums.get("right", window_px, weight_sigma_px)
                 or WeightedSums(right, (rmin, rmax), (cmin, cmax), window_px, weight_sigma_px))
    ncc = main_sums.ncc(template, (rmin, rmax), (cmin, cmax))
    n_rows, n_cols = ncc.shape
    # Candidates: the rows strictly inside the band (a peak on its edge rows may lie beyond them).
    top = 1 if n_rows >= 3 else 0
    inner = ncc[top:n_rows - top]
    i, j = _argmax2d(inner)
    i += top
    score = float(ncc[i, j])
    d_peak = u0 - (cmin + j)

    if j == 0 or j == n_cols - 1:
        at_image = (u0 - d_hi <= hw) if j == 0 else (u0 - d_lo >= wR - 1 - hw)
        limit = "the right image border" if at_image else "the disparity limit"
        raise GeometryError(f"the correlation peak (score {score:.3f}) is on the edge of the search range at "
                            f"disparity {d_peak} px ({limit}): the match may lie outside it", FIELD)
    edge_rows = [k for k in (i - 1, i + 1) if top and k in (0, n_rows - 1)]
    rising = [k for k in edge_rows if ncc[k, j - 1:j + 2].max() > score]
    if n_rows == 2 or rising:
        dy = v0 - (rmin + (rising[0] if rising else i))
        raise GeometryError(f"the correlation peak (score {score:.3f}) is on the edge of the +-{band_px} px row band "
                            f"(y-parallax {dy} px): linear texture, or the pair is not rectified that well", FIELD)
    if score < min_score:
        raise GeometryError(f"weak match: peak score {score:.3f} < min_score {min_score:g}", FIELD)

    profile = inner.max(axis=0)
    d_forward = u0 - (cmin + j + _parabola_offset(profile, j))   # the integer peak + a parabola, for the checks
    weight_ratio = weight_sigma_px / window_px
    right_sums: dict[int, WeightedSums] = {}

    def sums_for(size: int) -> WeightedSums:
        """Right-image sums for ``size`` windows over every centre the small windows search (made once)."""
        if size not in right_sums and sums is not None and sums.get("right", size, weight_ratio * size):
            right_sums[size] = sums.get("right", size, weight_ratio * size)
        if size not in right_sums:
            h, reach = size // 2, (shift_px if max_shift_curvature_px is not None else 0)
            rows = (max(v0 - reach - band_px, h), min(v0 + reach + band_px, hR - 1 - h))
            cols = (max(u0 - reach - d_hi, h), min(u0 + reach - d_lo, wR - 1 - h))
            right_sums[size] = WeightedSums(right, rows, cols, size, weight_ratio * size)
        return right_sums[size]

    disagreement = 0.0
    if check_window_px is not None:
        d_small = _check_second_window(sums_for(check_window_px), template, ncc, (i, j), (rmin, rmax), (cmin, cmax),
                                       u0 - cmin)
        disagreement = abs(d_small - d_forward)
    second = _check_ambiguity(profile, j, score, u0 - cmin, max_ambiguity)
    if max_lr_diff_px is not None:
        d_back = _check_left_right(left, right, (cmin + j, rmin + i), d_forward, (d_lo, d_hi), window_px, band_px,
                                   weight_sigma_px, max_lr_diff_px,
                                   sums and sums.get("left", window_px, weight_sigma_px))
        disagreement = max(disagreement, abs(d_back - d_forward))
    curvature = 0.0
    if max_shift_curvature_px is not None:
        curvature = _check_shifted_windows(left, sums_for(shift_window_px), (u0, v0), d_forward, (d_lo, d_hi),
                                           band_px, shift_window_px, shift_px, weight_ratio, max_shift_curvature_px,
                                           min_score, max_ambiguity, min_texture)

    # Subpixel peak: the quadratic through the matchTemplate samples, then refined on resampled windows.
    two_d = n_rows >= 3
    f3 = ncc[i - 1:i + 2, j - 1:j + 2] if two_d else ncc[i:i + 1, j - 1:j + 2]
    step, c_uu, rho = _quadratic_peak(f3, score)
    if abs(step[0]) > 1.0 or abs(step[1]) > 1.0:
        raise GeometryError(f"the correlation peak (score {score:.3f}) is not a 2D maximum: the quadratic fit puts it "
                            f"({step[0]:+.2f}, {step[1]:+.2f}) px away (a linear feature)", FIELD)
    x0, y0 = cmin + j, rmin + i
    x, y = x0 + step[0], y0 + step[1]
    resampler = None
    if REFINE_ITERATIONS:
        resampler = sums.right_spline if sums is not None else _Resampler(right, x0, y0, hw + 8)
    template_ncc = _TemplateNCC(template, mask)
    for _ in range(REFINE_ITERATIONS):
        f3 = _ncc_around(resampler, template_ncc, x, y, two_d, REFINE_SPACING_PX)
        step, c_uu, rho = _quadratic_peak(f3, score)
        step = (min(max(step[0], -1.0), 1.0) * REFINE_SPACING_PX, min(max(step[1], -1.0), 1.0) * REFINE_SPACING_PX)
        c_uu *= REFINE_SPACING_PX ** 2
        x, y = x + step[0], y + step[1]
        if abs(x - x0) > 1.0 or abs(y - y0) > 1.0:
            raise GeometryError(f"the correlation peak (score {score:.3f}) is not a 2D maximum: the subpixel fit moves "
                                f"it ({x - x0:+.2f}, {y - y0:+.2f}) px from the best sample (a linear feature)", FIELD)
        if max(abs(step[0]), abs(step[1])) < 1e-3:
            break
    else:
        if REFINE_ITERATIONS and max(abs(step[0]), abs(step[1])) > 0.02:
            raise GeometryError(f"the subpixel fit of the correlation peak (score {score:.3f}) does not converge "
                                f"(last step {max(abs(step[0]), abs(step[1])):.3f} px)", FIELD)

    if rho < min_score:
        raise GeometryError(f"weak match: score {rho:.3f} at the subpixel peak < min_score {min_score:g}", FIELD)

    n_eff = float(w.sum() ** 2 / (w ** 2).sum())
    sigma_noise = math.sqrt(2.0 * max(1.0 - rho, 0.0) / n_eff * c_uu)
    sigma = math.hypot(SIGMA_SCALE * sigma_noise, SIGMA_FLOOR_PX)

    u_r = x + (u - u0)
    v_r = y + (v - v0)
    return Match(uv_right_rect=np.array([u_r, v_r]), disparity_px=float(u - u_r), y_parallax_px=float(v - v_r),
                 score=rho, second_score=second, sigma_px=sigma, sigma_noise_px=sigma_noise,
                 disagreement_px=disagreement, shift_curvature_px=curvature)


# ---- consistency checks -------------------------------------------------------------------


def _parabola_offset(profile: np.ndarray, j: int) -> float:
    """Subpixel offset (samples, within +-0.5) of the parabola through profile[j-1:j+2]; 0 at an end or a flat top."""
    if j <= 0 or j >= len(profile) - 1:
        return 0.0
    a, b, c = float(profile[j - 1]), float(profile[j]), float(profile[j + 1])
    curvature = a - 2.0 * b + c
    return min(max(0.5 * (a - c) / curvature, -0.5), 0.5) if curvature < 0 else 0.0


def _argmax2d(a: np.ndarray) -> tuple[int, int]:
    """(row, column) of the first maximum of the 2D array ``a`` (``np.unravel_index(np.argmax(a))``)."""
    return divmod(int(a.argmax()), a.shape[1])


def _check_ambiguity(profile: np.ndarray, j: int, score: float, d_of_col0: int, max_ambiguity: float) -> float:
    """Best NCC outside the peak's lobe (walk down to the local minima on either side); refuse above the ratio.

    ``profile``: best NCC per column of the search strip (integer disparity ``d_of_col0 - column``).
    """
    values = profile.tolist()
    n_cols = len(values)
    lo = hi = j
    while lo > 0 and values[lo - 1] < values[lo]:
        lo -= 1
    while hi < n_cols - 1 and values[hi + 1] < values[hi]:
        hi += 1
    k, second = -1, -math.inf           # the first largest sample outside the lobe [lo, hi]
    if lo > 0:
        k = int(profile[:lo].argmax())
        second = values[k]
    if hi < n_cols - 1:
        k_right = hi + 1 + int(profile[hi + 1:].argmax())
        if values[k_right] > second:
            k, second = k_right, values[k_right]
    if k < 0:
        return -1.0
    if second / score > max_ambiguity:
        raise GeometryError(f"ambiguous match: second peak {second:.3f} at disparity {d_of_col0 - k} px vs "
                            f"{score:.3f} at {d_of_col0 - j} px (ratio {second / score:.3f} > max_ambiguity "
                            f"{max_ambiguity:g})", FIELD)
    return second


def _check_second_window(sums: WeightedSums, template: np.ndarray, ncc: np.ndarray, peak: tuple[int, int],
                         rows: tuple[int, int], cols: tuple[int, int], d_of_col0: int) -> float:
    """Refuse when the centre ``small_px`` x ``small_px`` part of the template finds its best match elsewhere.

    A window straddling a depth edge is pulled to the disparity of the stronger texture; a smaller window
    centred on the same pixel sees less of the other surface. Both search the same strip and rows; the
    integer peaks must agree within 1 px in u and v. ``sums``: the right image's sums for the small window
    (same relative Gaussian weight), covering the main search's window centres ``rows`` x ``cols``.
    Returns the small window's disparity (integer peak + parabola, pixels).
    """
    small_px = 2 * sums.hw + 1
    margin = (template.shape[0] - small_px) // 2
    small = template[margin:margin + small_px, margin:margin + small_px]
    ncc_small = sums.ncc(small, rows, cols)
    i2, j2 = _argmax2d(ncc_small)
    i, j = peak
    if abs(j2 - j) > 1 or abs(i2 - i) > 1:
        raise GeometryError(f"window sizes disagree: the {small_px} x {small_px} px window matches best at disparity "
                            f"{d_of_col0 - j2} px (NCC {ncc_small[i2, j2]:.3f}), the {template.shape[0]} x "
                            f"{template.shape[0]} px window at {d_of_col0 - j} px (NCC {ncc[i, j]:.3f}; "
                            f"row offset {i2 - i:+d}): the window may straddle a depth edge", FIELD)
    profile = ncc_small[i2]
    return d_of_col0 - (j2 + _parabola_offset(profile, j2))


def _check_left_right(left: np.ndarray, right: np.ndarray, cr: tuple[int, int], d_forward: float,
                      d_range: tuple[int, int], window_px: int, band_px: int, weight_sigma_px: float,
                      max_diff_px: float, left_sums: WeightedSums | None = None) -> float:
    """Match the right window at integer (c, r) back into the left image; refuse if it does not return.

    The back search covers left columns ``c + d`` for the same integer disparities ``d_range`` and rows
    ``r +- band_px``; its peak disparity (parabola subpixel) must be within ``max_diff_px`` of
    ``d_forward`` (the forward match's disparity at the same integer positions, pixels). Returns the
    back-match's disparity (``d_forward`` when there is no room to search back). ``left_sums``: the left
    image's sums for this window (None: computed over the strip).
    """
    c, r = cr
    hw = window_px // 2
    hL, wL = left.shape[:2]
    back_template = _gray(right[r - hw:r + hw + 1, c - hw:c + hw + 1])
    cmin, cmax = max(c + d_range[0], hw), min(c + d_range[1], wL - 1 - hw)
    rmin, rmax = max(r - band_px, hw), min(r + band_px, hL - 1 - hw)
    if cmax - cmin < 2 or rmin > rmax:
        return d_forward  # no room to search back (the forward peak is then at the image border: refused earlier)
    sums = left_sums or WeightedSums(left, (rmin, rmax), (cmin, cmax), window_px, weight_sigma_px, field="left_rect")
    profile = sums.ncc(back_template, (rmin, rmax), (cmin, cmax)).max(axis=0)
    jb = int(np.argmax(profile))
    d_back = cmin + jb + _parabola_offset(profile, jb) - c
    if abs(d_back - d_forward) > max_diff_px:
        raise GeometryError(f"left-right inconsistent: matched back from the right image at ({c}, {r}), the point "
                            f"lands at disparity {d_back:.2f} px (NCC {profile[jb]:.3f}) instead of "
                            f"{d_forward:.2f} px (|difference| {abs(d_back - d_forward):.2f} > max_lr_diff_px "
                            f"{max_diff_px:g}): an occlusion or a depth edge", FIELD)
    return d_back


SHIFT_DIRECTIONS = ((1, 0), (0, 1), (1, 1), (1, -1))
"""Lines through the pixel along which the shifted windows are placed (u, v), both ways."""


def _shifted_window_disparity(left: np.ndarray, sums: WeightedSums, uc: int, vc: int, d_range: tuple[int, int],
                              band_px: int, size: int, w: np.ndarray, min_score: float, max_ambiguity: float,
                              min_texture: float) -> float | None:
    """Disparity (integer peak + parabola) of the ``size`` x ``size`` left window centred on (uc, vc), or None.

    None (the window abstains) when the window is not inside the left image, its strip has no room, it has
    too little texture, its peak is weak (< ``min_score``), on the edge of the search range or of the row
    band, or ambiguous (second peak / best > ``max_ambiguity``): only a window that determines its own
    disparity may speak against the match. ``sums``: the right image's sums for ``size`` windows, covering
    every centre this window searches; ``w``: the texture measure's weights (the mask squared, float32).
    """
    hw = size // 2
    hL, wL = left.shape[:2]
    (r_lo, r_hi), (c_lo, c_hi) = sums.rows, sums.cols
    if uc - hw < 0 or uc + hw > wL - 1 or vc - hw < 0 or vc + hw > hL - 1:
        return None
    template = _gray(left[vc - hw:vc + hw + 1, uc - hw:uc + hw + 1])
    mean = float((w * template).sum() / w.sum())
    if math.sqrt(float((w * (template - mean) ** 2).sum() / w.sum())) < min_texture:
        return None
    cmin, cmax = max(uc - d_range[1], c_lo), min(uc - d_range[0], c_hi)
    rmin, rmax = max(vc - band_px, r_lo), min(vc + band_px, r_hi)
    if cmax - cmin < 2 or rmin > rmax:
        return None
    ncc = sums.ncc(template, (rmin, rmax), (cmin, cmax))
    top = 1 if ncc.shape[0] >= 3 else 0
    inner = ncc[top:ncc.shape[0] - top]
    i, j = _argmax2d(inner)
    score = float(inner[i, j])
    if score < min_score or j == 0 or j == inner.shape[1] - 1:
        return None
    if top and ((i == 0 and ncc[0, j - 1:j + 2].max() > score) or (i == inner.shape[0] - 1 and
                                                                   ncc[-1, j - 1:j + 2].max() > score)):
        return None
    profile = inner.max(axis=0)
    try:
        _check_ambiguity(profile, j, score, 0, max_ambiguity)
    except GeometryError:
        return None
    return uc - (cmin + j + _parabola_offset(profile, j))


def _check_shifted_windows(left: np.ndarray, sums: WeightedSums, uv0: tuple[int, int], d_forward: float,
                           d_range: tuple[int, int], band_px: int, size: int, shift: int, weight_ratio: float,
                           max_px: float, min_score: float, max_ambiguity: float, min_texture: float) -> float:
    """Refuse a pixel whose disparity the windows around it do not determine (near a depth edge).

    Windows of ``size`` x ``size`` px centred ``shift`` px from the pixel, both ways along u, v and the
    diagonals, are matched over the same disparities and rows (Fusiello, Roberto & Trucco 1997; Kang,
    Szeliski & Chai 2001: shiftable windows). On a smooth surface, slanted or not, the disparities
    d+ and d- of two opposite windows and the match's d0 lie on a line: d+ + d- - 2 d0 ~ 0. Near a
    depth edge the windows reaching across it find the other surface, and a window whose centre stays on
    the pixel's own side finds that side's disparity, so the second difference is about the disparity
    step. A line whose two windows both determine their disparity (see
    :func:`_shifted_window_disparity`) and whose second difference exceeds ``max_px`` refuses the match.
    Returns the largest |second difference| of the lines that could be tested (0 if none).
    """
    u0, v0 = uv0
    weights = gaussian_mask(size, weight_ratio * size) if weight_ratio > 0 else None
    w = np.ones((size, size), np.float32) if weights is None else weights.astype(np.float32) ** 2
    worst = 0.0
    for a, b in SHIFT_DIRECTIONS:
        ends = []
        for sign in (1, -1):   # a line one of whose windows abstains is not tested: the other one is not needed
            ends.append(_shifted_window_disparity(left, sums, u0 + sign * shift * a, v0 + sign * shift * b, d_range,
                                                  band_px, size, w, min_score, max_ambiguity, min_texture))
            if ends[-1] is None:
                break
        if None in ends:
            continue
        second = ends[0] + ends[1] - 2.0 * d_forward
        if abs(second) > max_px:
            lo, hi = min(ends + [d_forward]), max(ends + [d_forward])
            raise GeometryError(f"near a depth edge: {size} x {size} px windows shifted by +-({shift * a}, "
                                f"{shift * b}) px find disparities {ends[0]:.1f} and {ends[1]:.1f} px, the match "
                                f"{d_forward:.1f} px ({lo:.1f}..{hi:.1f} px; second difference {second:+.1f} px, "
                                f"|.| > max_shift_curvature_px {max_px:g}): the pixel's disparity is not determined "
                                "by the windows", FIELD)
        worst = max(worst, abs(second))
    return worst


# ---- helpers ------------------------------------------------------------------------------


def _valid_ncc(ncc: np.ndarray) -> np.ndarray:
    """float64 NCC samples with the invalid ones set to -1.

    Against a flat (e.g. saturated) right window OpenCV's masked ``TM_CCOEFF_NORMED`` divides by ~0 and
    returns NaN, inf or huge finite values (1e308): none is a match. Samples a rounding error above 1 are
    clipped to 1.
    """
    ncc = ncc.astype(np.float64)
    ncc[~(np.abs(ncc) <= 1.0 + 1e-4)] = -1.0
    np.minimum(ncc, 1.0, out=ncc)
    return np.maximum(ncc, -1.0, out=ncc)


def _quadratic_peak(f: np.ndarray, score: float) -> tuple[tuple[float, float], float, float]:
    """Peak of the quadratic through 3 x 3 (or 1 x 3) NCC samples centred on the best one.

    Returns the step (du, dv) from the centre sample, ``[(-H)^-1]_uu`` and the NCC at the peak,
    in units of the sample spacing (the 2 x 2 solve in closed form). Refuses a peak that is not a maximum.
    """
    rows = f.tolist()
    mid = rows[0] if len(rows) == 1 else rows[1]
    gu = 0.5 * (mid[2] - mid[0])
    Huu = mid[2] - 2.0 * mid[1] + mid[0]
    if len(rows) == 3:
        top, bottom = rows[0], rows[2]
        gv = 0.5 * (bottom[1] - top[1])
        Hvv = bottom[1] - 2.0 * mid[1] + top[1]
        Huv = 0.25 * (bottom[2] - bottom[0] - top[2] + top[0])
        det = Huu * Hvv - Huv * Huv
        if not (Huu < 0 and det > 0):
            raise GeometryError(f"the correlation peak (score {score:.3f}) is not a 2D maximum (a linear feature: "
                                "its position along itself is undetermined)", FIELD)
        step = ((Huv * gv - Hvv * gu) / det, (Huv * gu - Huu * gv) / det)     # -H^-1 g
        c_uu = -Hvv / det                                                      # [(-H)^-1]_uu
        rho = min(1.0, mid[1] + 0.5 * (gu * step[0] + gv * step[1]))
    else:
        if not Huu < 0:
            raise GeometryError(f"the correlation peak (score {score:.3f}) is flat along the row", FIELD)
        step = (-gu / Huu, 0.0)
        c_uu = -1.0 / Huu
        rho = min(1.0, mid[1] + 0.5 * gu * step[0])
    return step, c_uu, rho


_BSPLINE_POWERS = np.array([[1.0, 4.0, 1.0, 0.0],      # rows: 1, t, t^2, t^3; columns: taps -1 .. 2 (times 6)
                            [-3.0, 0.0, 3.0, 0.0],
                            [3.0, -6.0, 3.0, 0.0],
                            [-1.0, 3.0, -3.0, 1.0]]) / 6.0


def _bspline_weights(t: np.ndarray) -> np.ndarray:
    """(k, 4) cubic B-spline weights of the taps floor(x) - 1 .. floor(x) + 2 for the fractional parts ``t`` (k,)."""
    return np.power(t[:, None], np.arange(4.0)) @ _BSPLINE_POWERS


@functools.lru_cache(maxsize=16)
def _window_taps(k: int, hw: int) -> tuple[np.ndarray, np.ndarray]:
    """Tap offsets (1, 2 hw + 1, 4) of a window's samples from floor(centre), and the flat column (k, 2 hw + 1, 1)
    of window k's sample g in the (rows, k, 2 hw + 1) weights (:meth:`_Resampler._pass`)."""
    g = 2 * hw + 1
    offsets = np.arange(-hw, hw + 1)[None, :, None] + np.arange(-1, 3)[None, None, :]
    return offsets, (np.arange(k)[:, None, None] * g + np.arange(g)[None, :, None])


class _Resampler:
    """Grey values of the right image at arbitrary subpixel positions (cubic B-spline, exact coordinates).

    Not ``cv2.remap``: OpenCV quantises interpolation positions to 1/32 px, which
    shows up as a +-0.03 px dither of the refined peak. The spline is
    ``scipy.ndimage.spline_filter`` of the region (``mode="mirror"``), evaluated
    as a tensor product: every window of a grid of offsets shares its fractional
    position, so a window is two 4-tap passes (what ``map_coordinates`` computes,
    without its per-sample generic path).
    """

    PAD = 4  # mirrored coefficients on each side: positions may reach a few pixels past a clipped region

    def __init__(self, right: np.ndarray, x: float, y: float, half: int):
        hR, wR = right.shape[:2]
        self.c0, self.r0 = max(int(x) - half, 0), max(int(y) - half, 0)
        region = _gray(right[self.r0:min(int(y) + half + 1, hR), self.c0:min(int(x) + half + 1, wR)])
        coeffs = ndimage.spline_filter(region.astype(np.float64), order=3, mode="mirror")
        self.coeffs = np.pad(coeffs, self.PAD, mode="reflect")  # numpy's "reflect" is scipy's "mirror"

    @classmethod
    def whole_image(cls, image: np.ndarray) -> "_Resampler":
        """The resampler of the whole image: its coefficients computed once (a stored pair's, in :class:`PairSums`)
        and shared by every refinement in it; away from the image border they agree with a region's to ~1e-9."""
        return cls(image, 0, 0, max(image.shape[:2]))

    def _pass(self, positions: np.ndarray, hw: int, lo: int, n: int) -> np.ndarray:
        """(n, k, 2 hw + 1) banded weights: coefficient ``lo + i`` (padded index) -> sample g of window k."""
        base = np.floor(positions)
        k, g = len(positions), 2 * hw + 1
        offsets, column = _window_taps(k, hw)
        first = int(base.min()) + self.PAD - lo
        if first - hw - 1 < 0 or int(base.max()) + self.PAD - lo + hw + 2 > n - 1:
            raise GeometryError("the subpixel refinement left the resampled region", FIELD)
        row = base.astype(np.int64)[:, None, None] + (offsets + (self.PAD - lo))       # (k, 2hw+1, 4)
        weights = np.zeros(n * k * g)
        weights[(row * (k * g) + column).ravel()] = np.broadcast_to(
            _bspline_weights(positions - base)[:, None, :], row.shape).ravel()
        return weights.reshape(n, k, g)

    def grid(self, xs: np.ndarray, ys: np.ndarray, hw: int) -> np.ndarray:
        """(len(ys), len(xs), 2 hw + 1, 2 hw + 1) windows of the right image centred on every (x, y) of the grid
        ``xs`` x ``ys`` (image pixels)."""
        xs = np.asarray(xs, dtype=np.float64) - self.c0
        ys = np.asarray(ys, dtype=np.float64) - self.r0
        c_lo = max(int(np.floor(xs.min())) - hw - 1 + self.PAD, 0)
        c_hi = min(int(np.floor(xs.max())) + hw + 3 + self.PAD, self.coeffs.shape[1])
        r_lo = max(int(np.floor(ys.min())) - hw - 1 + self.PAD, 0)
        r_hi = min(int(np.floor(ys.max())) + hw + 3 + self.PAD, self.coeffs.shape[0])
        wx = self._pass(xs, hw, c_lo, c_hi - c_lo).reshape(c_hi - c_lo, -1)     # (cols, x * g)
        wy = self._pass(ys, hw, r_lo, r_hi - r_lo).reshape(r_hi - r_lo, -1)     # (rows, y * h)
        out = wy.T @ (self.coeffs[r_lo:r_hi, c_lo:c_hi] @ wx)                    # (y * h, x * g)
        return out.reshape(len(ys), 2 * hw + 1, len(xs), 2 * hw + 1).transpose(0, 2, 1, 3)


def _ncc_around(resampler: _Resampler, template: "_TemplateNCC", x: float, y: float, two_d: bool,
                h: float) -> np.ndarray:
    """NCC of the template at (x, y) + h {-1, 0, 1}^2 (or h {-1, 0, 1} x {0}) of the right image.

    The same weighted NCC as ``cv2.matchTemplate(..., TM_CCOEFF_NORMED, mask)`` (products weighted by
    ``mask**2``, means by ``mask``), evaluated for the 9 (or 3) resampled windows at once, in float64.
    """
    hw = template.hw
    offsets_v = np.array((-h, 0.0, h) if two_d else (0.0,))
    patches = resampler.grid(x + np.array((-h, 0.0, h)), y + offsets_v, hw)
    n_v = len(offsets_v)
    return _valid_ncc(template.ncc(patches.reshape(n_v * 3, -1)).reshape(n_v, 3))


class _TemplateNCC:
    """The template's side of :func:`_weighted_ncc_of_patches`, computed once per match for the refinement.

    Per window: ``sum M^2 (T - a)(P - b)`` and ``sum M^2 (P - b)^2`` expanded into products of P with fixed
    vectors (one matrix product for all windows), instead of forming ``M (P - b)`` window by window. Agrees with
    the reference to ~1e-12 (grey levels are O(100), textured windows have variances >= ``MIN_TEXTURE^2``).
    """

    FLAT = 1e-12  # a window whose weighted variance is below this times its weighted mean square is flat (NaN)

    def __init__(self, template: np.ndarray, mask):
        self.hw = template.shape[0] // 2
        T = template.astype(np.float64).ravel()
        M = np.ones_like(T) if mask is None else mask.astype(np.float64).ravel()
        m_sum = M.sum()
        t = M * (T - (M @ T) / m_sum)                                            # M (T - a)
        self.MM = M * M
        self.V = np.column_stack([M / m_sum, M * t, self.MM])
        self.mt_sum, self.mm_sum, self.tt = float(M @ t), float(self.MM.sum()), float(t @ t)

    def ncc(self, P: np.ndarray) -> np.ndarray:
        """(n,) NCC of the template against the (n, (2 hw + 1)^2) windows ``P`` (NaN when flat)."""
        s = P @ self.V
        b = s[:, 0]                                                              # the windows' weighted means
        square = (P * P) @ self.MM
        qq = square - 2.0 * b * s[:, 2] + b * b * self.mm_sum                   # sum M^2 (P - b)^2
        qq[~(qq > self.FLAT * square)] = np.nan
        return (s[:, 1] - b * self.mt_sum) / np.sqrt(qq * self.tt)


def _weighted_ncc_of_patches(patches: np.ndarray, template: np.ndarray, mask) -> np.ndarray:
    """(n,) masked TM_CCOEFF_NORMED of the template against each of the (n, h, w) windows (NaN when flat)."""
    T = template.astype(np.float64).ravel()
    M = np.ones_like(T) if mask is None else mask.astype(np.float64).ravel()
    m_sum = M.sum()
    t = M * (T - (M @ T) / m_sum)                                                # M (T - a)
    P = patches.reshape(len(patches), -1).astype(np.float64)
    q = M * (P - (P @ M / m_sum)[:, None])                                       # M (I - b), per window
    with np.errstate(divide="ignore", invalid="ignore"):
        return (q @ t) / np.sqrt(np.einsum("ij,ij->i", q, q) * (t @ t))
