"""Victoria Park (gtsam's planar landmark dataset): its loader, and LocalSAM against a plain
gtsam ISAM2 loop built here from the file's raw rows (not through the loader's messages)."""

from __future__ import annotations

import math
from pathlib import Path

import gtsam
import msgspec
import numpy as np
import pytest

from robot_agent.local_sam import LocalSAM, landmark_key, pose_key
from world_server.mrclam import DatasetError
from world_server.victoria_park import load_victoria_park

DATA = Path(__file__).resolve().parents[2] / "shared/data/victoria_park/victoria_park.txt"
needs_data = pytest.mark.skipif(not DATA.is_file(), reason=f"Victoria Park not at {DATA}")
PRIOR = (1e-3, 1e-3)


@pytest.fixture(scope="module")
def vp():
    return load_victoria_park(DATA)


@needs_data
def test_loader_reads_the_whole_file(vp):
    assert vp.steps == 6969 and len(vp.odometry) == 6968
    assert vp.sightings.shape == (3640, 5)
    assert np.unique(vp.sightings[:, 1]).size == 151
    assert np.all(np.diff(vp.sightings[:, 0]) >= 0)
    np.testing.assert_allclose(vp.odometry[10].sigmas(), (0.01, 0.002, 0.002))
    assert vp.sigma_bearing == pytest.approx(0.2) and vp.sigma_range == pytest.approx(0.4**0.5)


@pytest.mark.parametrize(("text", "what"), [
    ("ODOMETRY 0 1 0.1 0 0 0.0001 0 0 4e-06 0 4e-06\nODOMETRY 2 3 0.1 0 0 1 0 0 1 0 1\n",
     ":2: ODOMETRY from pose 2"),
    ("ODOMETRY 0 1 0.1 0 0 0.0001 1e-5 0 4e-06 0 4e-06\n", ":1: ODOMETRY: covariance"),
    ("ODOMETRY 0 1 0.1 zero 0 1 0 0 1 0 1\n", ":1: ODOMETRY: not a number"),
    ("ODOMETRY 0 1 0.1 nan 0 1 0 0 1 0 1\n", ":1: ODOMETRY: non-finite"),
    ("ODOMETRY 0 1 0.1 0 0 1 0 0 1 0\n", ":1: ODOMETRY: expected 11 values"),
    ("ODOMETRY 0 1 0.1 0 0 1 0 0 1 0 1\nLANDMARK 7 5 1 1 0.4 0 0.4\n", "pose 7, not in"),
    ("VERTEX 0 0 0 0\n", ":1: unknown record"),
    ("", "no ODOMETRY rows"),
])
def test_bad_files_are_refused_naming_the_line(tmp_path, text, what):
    p = tmp_path / "vp.txt"
    p.write_text(text)
    with pytest.raises(DatasetError, match=what):
        load_victoria_park(p)


def _raw_rows(limit: int):
    """The first ``limit`` poses straight from the file: per pose id, the odometry row
    reaching it and its sightings (pose id, landmark id, dx, dy, v1)."""
    odo, seen = [], []
    for line in DATA.read_text().splitlines():
        p = line.split()
        if p[0] == "ODOMETRY" and len(odo) < limit - 1:
            odo.append([float(x) for x in p[1:]])
        elif p[0] == "LANDMARK":
            seen.append([float(x) for x in p[1:]])
    return odo, seen


def _plain_isam2(limit: int) -> gtsam.Values:
    """Plain gtsam ISAM2 (its default parameters) over the first ``limit`` poses: the
    covariances of the file as gtsam Gaussians, sightings as load2D makes them."""
    odo, seen = _raw_rows(limit)
    chain = [int(odo[0][0])] + [int(r[1]) for r in odo]
    step_of = {pid: k for k, pid in enumerate(chain)}
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    known: set[int] = set()
    for k in range(len(chain)):
        f, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            pose = gtsam.Pose2()
            f.add(gtsam.PriorFactorPose2(pose_key(0), pose, gtsam.noiseModel.Diagonal.Sigmas(
                np.array([PRIOR[0], PRIOR[0], PRIOR[1]]))))
        else:
            r = odo[k - 1]
            u = gtsam.Pose2(r[2], r[3], r[4])
            cov = np.array([[r[5], r[6], r[7]], [r[6], r[8], r[9]], [r[7], r[9], r[10]]])
            f.add(gtsam.BetweenFactorPose2(pose_key(k - 1), pose_key(k), u,
                                           gtsam.noiseModel.Gaussian.Covariance(cov)))
            pose = isam.calculateEstimatePose2(pose_key(k - 1)).compose(u)
        v.insert(pose_key(k), pose)
        for s in seen:
            if step_of.get(int(s[0])) != k:
                continue
            lid, dx, dy, v1 = int(s[1]), s[2], s[3], s[4]
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([math.sqrt(v1 / 10), math.sqrt(v1)]))
            f.add(gtsam.BearingRangeFactor2D(pose_key(k), landmark_key(lid),
                                             gtsam.Rot2(math.atan2(dy, dx)), math.hypot(dx, dy),
                                             noise))
            if lid not in known:
                known.add(lid)
                v.insert(landmark_key(lid), pose.transformFrom(gtsam.Point2(dx, dy)))
        isam.update(f, v)
    return isam.calculateEstimate()


def _local_sam(vp, limit: int, isotropic: bool = False) -> LocalSAM:
    sam = LocalSAM(*PRIOR, params=gtsam.ISAM2Params())  # gtsam's defaults, as the loop
    for k in range(limit):
        z, ids = vp.at(k)
        o = vp.odometry[k - 1] if k else None
        if o is not None and isotropic:
            o = msgspec.structs.replace(o, sigma_y=None)
        sam.update(k, o, z, ids, vp.sigma_bearing, vp.sigma_range)
    return sam


@needs_data
def test_prefix_equals_plain_gtsam_isam2(vp):
    """500 poses through LocalSAM (gtsam's default ISAM2 parameters) equal plain ISAM2 on the
    graph built here from the raw rows, per-axis odometry sigmas included, to 1e-6 m;
    with one sigma for both axes (the file's x sigma) they do not."""
    limit = 500
    plain = _plain_isam2(limit)
    sam = _local_sam(vp, limit)
    ids = sam.landmark_ids.tolist()
    assert len(ids) > 10
    want = np.array([plain.atPoint2(landmark_key(i)) for i in ids])
    np.testing.assert_allclose(sam.landmark_xy(), want, atol=1e-6, rtol=0)
    last = plain.atPose2(pose_key(limit - 1))
    got = sam.pose()
    assert abs(got.x() - last.x()) < 1e-6 and abs(got.y() - last.y()) < 1e-6
    iso = _local_sam(vp, limit, isotropic=True)
    assert np.abs(iso.landmark_xy() - want).max() > 1e-3
