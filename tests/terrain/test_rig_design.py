"""Rovira-Mas section 4: stereo rig design, the stereo equations worked by hand.

Assumed for the paper's examples (the paper gives baselines, lenses and ranges,
not the sensor): a 1280 x 960 sensor of 4.65 um pixels (a 1/2" CCD,
5.952 x 4.464 mm) and a 0.25 px disparity sigma.
"""

import json
import math

import pytest
from click.testing import CliRunner

from mri3d.cli import main
from mri3d.errors import InputError
from mri3d.terrain.rig_design import rig_design

P_UM, W, H, SIGMA = 4.65, 1280, 960, 0.25

# (baseline m, focal mm) of the paper's rigs, all evaluated out to 12 m.
PAPER_RIGS = [(0.15, 16.0), (0.20, 8.0), (0.20, 12.0)]


@pytest.mark.parametrize("B, F", PAPER_RIGS)
def test_paper_rigs_element_by_element(B, F):
    out = rig_design(B, F, P_UM, W, H, SIGMA, ranges_m=(2.0, 12.0))
    f = F / (P_UM * 1e-3)  # mm / mm-per-pixel
    assert out["focal_px"] == pytest.approx(f, rel=1e-12)
    sw, sh = W * P_UM * 1e-3, H * P_UM * 1e-3  # sensor size, mm
    assert out["hfov_deg"] == pytest.approx(math.degrees(2 * math.atan(sw / (2 * F))), rel=1e-12)
    assert out["vfov_deg"] == pytest.approx(math.degrees(2 * math.atan(sh / (2 * F))), rel=1e-12)
    assert out["dfov_deg"] == pytest.approx(math.degrees(2 * math.atan(math.hypot(sw, sh) / (2 * F))), rel=1e-12)
    # The left camera's right edge ray X = Z W/(2f) meets the right camera's left edge ray X = B - Z W/(2f).
    z_min = B * f / W
    assert out["min_overlap_range_m"] == pytest.approx(z_min, rel=1e-12)
    for row, z in zip(out["ranges"], (2.0, 12.0)):
        assert row["range_m"] == z
        assert row["disparity_px"] == pytest.approx(f * B / z, rel=1e-12)
        # dZ from differentiating Z = f B / d at d = f B / Z.
        d = f * B / z
        assert row["depth_error_m"] == pytest.approx(f * B / d ** 2 * SIGMA, rel=1e-12)
        assert row["depth_error_m"] == pytest.approx(z * z / (f * B) * SIGMA, rel=1e-12)
        assert row["field_width_m"] == pytest.approx(2 * z * math.tan(math.radians(out["hfov_deg"]) / 2), rel=1e-12)
        assert row["stereo_width_m"] == pytest.approx(z * sw / F - B, rel=1e-12)
        assert row["field_height_m"] == pytest.approx(z * sh / F, rel=1e-12)
        assert row["in_stereo_field"] is (z >= z_min)


def test_paper_numbers_at_12_m():
    """The figures quoted in the report, to 4 significant digits."""
    r15_16, r20_8, r20_12 = (rig_design(B, F, P_UM, W, H, SIGMA, ranges_m=(12.0,)) for B, F in PAPER_RIGS)
    assert r15_16["focal_px"] == pytest.approx(3440.86, abs=0.01)
    assert r15_16["hfov_deg"] == pytest.approx(21.07, abs=0.01)
    assert r15_16["min_overlap_range_m"] == pytest.approx(0.4032, abs=1e-4)
    assert r15_16["ranges"][0]["disparity_px"] == pytest.approx(43.01, abs=0.01)
    assert r15_16["ranges"][0]["depth_error_m"] == pytest.approx(0.06975, abs=1e-5)
    assert r20_8["ranges"][0]["depth_error_m"] == pytest.approx(0.1046, abs=1e-4)
    assert r20_12["ranges"][0]["depth_error_m"] == pytest.approx(0.06975, abs=1e-5)  # 0.20 * 12 == 0.15 * 16
    assert r20_8["hfov_deg"] == pytest.approx(40.81, abs=0.01)


def test_doubling_the_baseline_halves_the_depth_error_and_doubles_the_overlap_start():
    a = rig_design(0.15, 16, P_UM, W, H)
    b = rig_design(0.30, 16, P_UM, W, H)
    for ra, rb in zip(a["ranges"], b["ranges"]):
        assert rb["depth_error_m"] == pytest.approx(ra["depth_error_m"] / 2, rel=1e-12)
        assert rb["disparity_px"] == pytest.approx(2 * ra["disparity_px"], rel=1e-12)
    assert b["min_overlap_range_m"] == pytest.approx(2 * a["min_overlap_range_m"], rel=1e-12)
    assert b["hfov_deg"] == a["hfov_deg"]
    # Depth error grows with the square of the range: 12 m vs 2 m is 36 times.
    by_z = {r["range_m"]: r["depth_error_m"] for r in a["ranges"]}
    assert by_z[12.0] == pytest.approx(36 * by_z[2.0], rel=1e-12)


def test_range_for_a_depth_error_limit():
    out = rig_design(0.15, 16, P_UM, W, H, SIGMA, max_depth_error_m=0.5, ranges_m=(12.0, 40.0))
    f = 16 / (P_UM * 1e-3)
    z = math.sqrt(0.5 * f * 0.15 / SIGMA)
    assert out["max_range_m"] == pytest.approx(z, rel=1e-12)
    # At that range the error is the limit exactly.
    at = rig_design(0.15, 16, P_UM, W, H, SIGMA, ranges_m=(z,))
    assert at["ranges"][0]["depth_error_m"] == pytest.approx(0.5, rel=1e-12)
    assert [r["within_max_error"] for r in out["ranges"]] == [True, False]
    assert rig_design(0.15, 16, P_UM, W, H)["max_range_m"] is None


def test_nearer_than_the_overlap_is_flagged():
    out = rig_design(0.15, 16, P_UM, W, H, ranges_m=(0.3, 0.5))
    assert [r["in_stereo_field"] for r in out["ranges"]] == [False, True]
    assert out["ranges"][0]["stereo_width_m"] == 0.0
    # Where the overlap starts the disparity is the whole image width.
    z_min = out["min_overlap_range_m"]
    assert rig_design(0.15, 16, P_UM, W, H, ranges_m=(z_min,))["ranges"][0]["disparity_px"] == pytest.approx(W)


@pytest.mark.parametrize("kwargs, field", [
    ({"baseline_m": 0}, "baseline_m"), ({"focal_mm": -8}, "focal_mm"), ({"pixel_um": float("nan")}, "pixel_um"),
    ({"width_px": 0}, "width_px"), ({"height_px": 2.5}, "height_px"), ({"disparity_sigma_px": 0}, "disparity_sigma_px"),
    ({"max_depth_error_m": -1}, "max_depth_error_m"), ({"ranges_m": (5, 0)}, "ranges_m"), ({"ranges_m": ()}, "ranges_m"),
])
def test_bad_input_is_refused_naming_the_field(kwargs, field):
    args = {"baseline_m": 0.15, "focal_mm": 16, "pixel_um": P_UM, "width_px": W, "height_px": H, **kwargs}
    with pytest.raises(InputError) as exc:
        rig_design(**args)
    assert exc.value.field == field


BASE = ["rig-design", "--baseline-m", "0.15", "--focal-mm", "16", "--pixel-um", "4.65",
        "--width-px", "1280", "--height-px", "960"]


def test_cli_json_and_table():
    res = CliRunner().invoke(main, BASE + ["--max-depth-error-m", "0.5", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out == json.loads(json.dumps(rig_design(0.15, 16, P_UM, W, H, max_depth_error_m=0.5)))
    res = CliRunner().invoke(main, BASE + ["--range-m", "12", "--range-m", "0.2"])
    assert res.exit_code == 0, res.output
    assert "21.07 deg horizontal" in res.output and "0.403 m" in res.output
    assert "0.0698" in res.output and "(not seen by both)" in res.output


def test_cli_bad_input_is_one_line_exit_2():
    res = CliRunner().invoke(main, BASE[:2] + ["0"] + BASE[3:])
    assert res.exit_code == 2
    assert res.output.strip() == "mri3d: error: baseline_m: must be a finite number greater than 0"
