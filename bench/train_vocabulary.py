"""Train the VLAD vocabulary that ships in mri3d/data/vlad_k64.npy (see mri3d.relocalize.retrieval).

k-means (faiss, seed 1) of RootSIFT descriptors of the images bundled in fixtures/ (the 20
Karlsruhe street images, the Middlebury Motorcycle pair and the KITTI frames): a generic
vocabulary of outdoor street and indoor clutter, independent of the evaluation scenes
(Strecha, Lund, the synthetic suite are not used).

    python bench/train_vocabulary.py [--k 64] [--out mri3d/data/vlad_k64.npy]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mri3d.relocalize.retrieval import train_vocabulary  # noqa: E402
from mri3d.vision.features import extract  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--out", default=str(ROOT / "mri3d" / "data" / "vlad_k64.npy"))
    args = ap.parse_args()
    paths = sorted(p for p in (ROOT / "fixtures").rglob("*") if p.suffix.lower() in (".png", ".jpg"))
    descs = []
    for p in paths:
        gray = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if gray is not None:
            descs.append(extract(gray, max_features=4000)[1])
    x = np.concatenate(descs)
    print(f"{len(paths)} images, {len(x)} descriptors", file=sys.stderr)
    np.save(args.out, train_vocabulary(x, args.k))
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
