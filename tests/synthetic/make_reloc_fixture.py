"""Write fixtures/reloc_synthetic/: a small rendered stereo drive and query photos with exact truth.

    python -m tests.synthetic.make_reloc_fixture [--out fixtures/reloc_synthetic]

Five stereo pairs 1.5 m apart (tests/synthetic/far_drive.py, seed ``SEED``: not the seed on which
mri3d.relocalize.query's observation factor was calibrated, bench/relocalize_far.py's 2031), 576 x 216 px with
2 grey levels of sensor noise, and photos from other places inside the drive and 5-25 m beyond its last pair. ``truth.json`` holds K, the
poses (T_enu_from_cam, ENU metres) and what each photo is; tests/relocalize/test_relocalize.py ingests the pairs with
exact stored poses and checks the relocalised photos' covariance against this truth.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from . import far_drive

SEED = 7001
SIZE = (576, 216)
FOCAL_PX = 336.0
PAIRS, STEP_M = 5, 1.5
INSIDE, BEYOND, BEYOND_M = 6, 4, (5.0, 25.0)


def generate(out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)
    scene = far_drive.street(SEED)
    K = far_drive.camera(*SIZE, FOCAL_PX)
    noise = np.random.default_rng(SEED + 1)
    truth = {"seed": SEED, "size_px": list(SIZE), "K": K.tolist(), "baseline_m": far_drive.BASELINE_M,
             "pairs": [], "queries": []}
    for k, (T_left, T_right) in enumerate(far_drive.stereo_drive(PAIRS, STEP_M, rng)):
        names = [f"left_{k}.png", f"right_{k}.png"]
        for name, T in zip(names, (T_left, T_right)):
            cv2.imwrite(str(out / name), far_drive.photo(scene, K, T, SIZE, noise), [cv2.IMWRITE_PNG_COMPRESSION, 9])
        truth["pairs"].append({"left": names[0], "right": names[1], "T_enu_from_left": T_left.tolist()})
    for q, (kind, past_m, T) in enumerate(far_drive.queries((PAIRS - 1) * STEP_M, rng, INSIDE, BEYOND, BEYOND_M)):
        name = f"query_{q}.png"
        cv2.imwrite(str(out / name), far_drive.photo(scene, K, T, SIZE, noise), [cv2.IMWRITE_PNG_COMPRESSION, 9])
        truth["queries"].append({"path": name, "kind": kind, "past_last_pair_m": past_m, "T_enu_from_cam": T.tolist()})
    (out / "truth.json").write_text(json.dumps(truth, indent=1))
    return truth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[2] / "fixtures" / "reloc_synthetic"))
    generate(Path(ap.parse_args().out))


if __name__ == "__main__":
    main()
