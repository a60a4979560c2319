"""`mri3d terrain build --follow` as a real process: a pair ingested while it follows enters the map.

The follower runs as a subprocess on a database holding the first 9 real Karlsruhe pairs; once it has
written that map, the 10th pair is ingested into the same database from this process. The test waits on
progress (the follower's stderr lines and the map file changing; only a long stall fails it, no fixed
clock), then checks that the map now holds the new pair's points, equals the off-line map of the 10 pairs
point for point, is on record, and that SIGINT stops the follower cleanly with the last map's report.
"""

from __future__ import annotations

import json
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import KARLSRUHE_MANIFEST, absolute

from mri3d.db.store import Store
from mri3d.ingest.drive import ingest
from mri3d.ingest.manifest import load_manifest
from mri3d.terrain.maps import TerrainOptions, build_terrain, maps_json, pair_points, select_pairs
from mri3d.terrain.writers import read_ply

pytestmark = pytest.mark.slow  # minutes of real processes: `make test-slow` and CI run it, `make test` does not

CLI = [sys.executable, "-c", "from mri3d.cli import main; main()"]
DRIVE = "2010_03_09_drive_0023"
STRIDE = 8
STALL_S = 600.0  # only this long with no sign of progress at all fails the test
MAP_LINE = re.compile(r"^map (\d+): (\d+) pairs, (\d+) points$")


class Follower:
    """The follower process; stderr lines go to a queue (read by a thread), stdout is collected."""

    def __init__(self, cmd: list[str], watch: Path):
        self.watch = watch
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.stderr: list[str] = []
        self.stdout: list[str] = []
        self._threads = [threading.Thread(target=self._read_err, daemon=True),
                         threading.Thread(target=lambda: self.stdout.extend(self.proc.stdout), daemon=True)]
        for t in self._threads:
            t.start()

    def _read_err(self) -> None:
        for line in self.proc.stderr:
            self.stderr.append(line)
            self.lines.put(line.rstrip("\n"))

    def _file_state(self):
        try:
            st = self.watch.stat()
            return st.st_size, st.st_mtime_ns, st.st_ino
        except FileNotFoundError:
            return None

    def next_map(self) -> tuple[int, int, int]:
        """(map id, pairs, points) of the next map the follower reports; waits on its progress."""
        last, since = (len(self.stderr), self._file_state()), time.monotonic()
        while True:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                line = None
            if line is not None:
                m = MAP_LINE.match(line)
                if m:
                    return int(m[1]), int(m[2]), int(m[3])
            if self.proc.poll() is not None and self.lines.empty():
                pytest.fail(f"the follower ended ({self.proc.returncode}): {''.join(self.stderr)[-2000:]}")
            now = (len(self.stderr), self._file_state())
            if now != last:
                last, since = now, time.monotonic()
            elif time.monotonic() - since > STALL_S:
                self.proc.kill()
                pytest.fail(f"the follower showed no progress for {STALL_S:.0f} s: {''.join(self.stderr)[-2000:]}")

    def stop(self) -> tuple[int, str]:
        """SIGINT, then wait for it to end (it finishes at most the rebuild in hand): (exit code, stdout)."""
        self.proc.send_signal(signal.SIGINT)
        last, since = len(self.stderr), time.monotonic()
        while self.proc.poll() is None:
            time.sleep(0.05)
            if len(self.stderr) != last:
                last, since = len(self.stderr), time.monotonic()
            elif time.monotonic() - since > STALL_S:
                self.proc.kill()
                pytest.fail("the follower did not stop after SIGINT")
        for t in self._threads:
            t.join()
        return self.proc.returncode, "".join(self.stdout)


def manifest_of(tmp_path: Path, n_pairs: int) -> Path:
    m = absolute(json.loads(KARLSRUHE_MANIFEST.read_text()))
    m["pairs"] = m["pairs"][:n_pairs]
    path = tmp_path / f"karlsruhe-{n_pairs}.json"
    path.write_text(json.dumps(m))
    return path


def test_follow_adds_a_pair_ingested_while_it_runs(tmp_path):
    db = tmp_path / "db.sqlite"
    on = tmp_path / "follow.ply"
    with Store(db) as store:
        assert ingest(store, load_manifest(manifest_of(tmp_path, 9)), features=False).stored == 9
    follower = Follower(CLI + ["terrain", "build", "--db", str(db), "--out", str(on), "--stride", str(STRIDE),
                               "--min-spacing-m", "0", "--follow", "--json"], on)
    try:
        first_id, first_pairs, first_points = follower.next_map()
        assert first_pairs == 9
        _, before = read_ply(on)
        before = before.copy()
        assert len(before) == first_points > 1000

        # one more pair of the same drive, ingested from another process while the follower runs
        with Store(db) as store:
            report = ingest(store, load_manifest(manifest_of(tmp_path, 10)), features=False)
            assert (report.stored, report.already_stored) == (1, 9)
        map_id, pairs, points = follower.next_map()
    except BaseException:
        follower.proc.kill()
        raise
    code, out = follower.stop()

    assert (pairs, map_id) == (10, first_id + 1)
    _, after = read_ply(on)
    assert len(after) == points > len(before)
    options = TerrainOptions(min_spacing_m=0.0, stride_px=STRIDE)
    with Store(db) as store:
        # the new pair's own points are in the map now, after the 9 pairs' points, which are unchanged
        used, _ = select_pairs(store, 1, 0.0)
        new_pair = max(used, key=lambda p: p["pair_id"])
        p_new, rgb_new, _ = pair_points(store, new_pair, options)
        assert len(p_new) > 100
        np.testing.assert_array_equal(after[:len(before)], before)
        tail = after[len(before):]
        assert len(tail) == len(p_new)
        np.testing.assert_array_equal(np.column_stack([tail["x"], tail["y"], tail["z"]]), p_new)
        np.testing.assert_array_equal(np.column_stack([tail["red"], tail["green"], tail["blue"]]), rgb_new)
        # and the followed map is the off-line map of the same 10 pairs, point for point
        off = build_terrain(store, DRIVE, tmp_path / "offline.ply", options)
        assert off["pairs_used"] == 10
        _, offline = read_ply(tmp_path / "offline.ply")
        np.testing.assert_array_equal(after, offline)
        # both maps are on record, the newest with the 10 pairs
        recorded = {m["id"]: m for m in maps_json(store)}
        assert recorded[map_id]["pairs_used"] == 10 and recorded[map_id]["points"] == points
        assert recorded[first_id]["pairs_used"] == 9
    # SIGINT stopped it cleanly: exit 0, the last complete map's report, no partial file left behind
    assert code == 0, "".join(follower.stderr)
    final = json.loads(out)
    assert (final["map_id"], final["pairs_used"], final["points_written"]) == (map_id, 10, points)
    assert "stopped following" in "".join(follower.stderr)
    assert sorted(p.name for p in tmp_path.glob(".*partial*")) == []
