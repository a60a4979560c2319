"""A small mri3d database for write tests: one synthetic KITTI stereo pair (images 1 and 2) whose true camera
poses are known, and control points for image 1 computed from the synthetic world (exact, or shifted).

Used by the token, pose-restore and resection-move tests. Imports mri3d only to ingest.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tests.synthetic.kitti_drive import write_synthetic_drive

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "fixtures"
GEOID_GRID = FIXTURES / "geoid" / "egm96_15_central_europe.gtx"


@dataclass(frozen=True)
class PosedDb:
    path: Path                 # the database file
    T_enu_from_cam: np.ndarray  # (4, 4) true pose of image 1 (camera 2, frame 0), project ENU metres
    X_enu: np.ndarray          # (N, 3) control points seen by image 1, ENU metres
    uv: np.ndarray             # (N, 2) their pixels in image 1
    origin: tuple[float, float, float]  # project ENU origin: lat_deg, lon_deg, ellipsoidal h_m

    def control_points(self, shift_enu_m=(0.0, 0.0, 0.0)) -> list[dict]:
        """Image 1's control points as the API takes them (xyz = lon, lat, h in EPSG:4979), the world moved by
        ``shift_enu_m`` (a resection from them moves the camera by exactly that shift)."""
        from mri3d.frames.geodesy import LocalFrame

        geo = LocalFrame(*self.origin).geodetic_from_enu(self.X_enu + np.asarray(shift_enu_m, float))
        return [{"id": f"G{k}", "px": self.uv[k].tolist(), "xyz": [geo[k, 1], geo[k, 0], geo[k, 2]]}
                for k in range(len(self.uv))]

    def gcp_list(self, path: Path, shift_enu_m=(0.0, 0.0, 0.0), image: str = "left.png") -> Path:
        """The same control points as an OpenDroneMap gcp_list.txt for ``mri3d resect``."""
        rows = ["WGS84"] + [f"{p['xyz'][0]:.12f} {p['xyz'][1]:.12f} {p['xyz'][2]:.6f} {p['px'][0]:.6f} "
                            f"{p['px'][1]:.6f} {image} {p['id']}" for p in self.control_points(shift_enu_m)]
        path.write_text("\n".join(rows) + "\n")
        return path


def build_posed_db(tmp_path: Path, n_points: int = 40) -> PosedDb:
    """Write the synthetic drive under ``tmp_path``, ingest it into ``tmp_path/posed.sqlite``."""
    from mri3d.db.store import Store
    from mri3d.ingest.drive import ingest
    from mri3d.ingest.kitti import kitti_source

    drive = write_synthetic_drive(tmp_path, FIXTURES / "kitti" / "2011_09_26", GEOID_GRID.resolve(), n_frames=1)
    path = tmp_path / "posed.sqlite"
    with Store(path) as store:
        ingest(store, kitti_source(drive.drive_dir, geoid_grid=GEOID_GRID))
    T = drive.T_enu_from_cam[2][0]
    rng = np.random.default_rng(4)
    uv = np.column_stack([rng.uniform(50, 1190, n_points), rng.uniform(40, 370, n_points)])
    X, surface = drive.scene.hit_points(drive.K[2], T, uv)
    keep = surface >= 0
    return PosedDb(path, T, X[keep], uv[keep], tuple(drive.origin_lat_lon_h))
