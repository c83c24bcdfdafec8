"""The neighborhood's map consistency test (neighborhood.consistency_alpha): each map's chi2
at the fused solution against its distribution (linear-Gaussian oracle over many seeds),
and a distorted map found among consistent ones."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from robot_agent.association import FrameLink
from robot_agent.condense import Condensed
from robot_agent.neighborhood import inconsistent_map, map_residuals, solve_neighborhood

N_LANDMARKS = 10
FRAMES = {0: gtsam.Pose2(), 1: gtsam.Pose2(0.7, -1.0, 0.4), 2: gtsam.Pose2(-1.2, 0.3, -0.6),
          3: gtsam.Pose2(0.1, 1.1, 1.3)}


def _maps(rng, sigma=0.01, distort: int | None = None, shift: float = 0.3):
    """Every robot maps every landmark of one world in its own frame: a sample of a random
    correlated Gaussian (information ``h``) around the truth, so each map's error is
    exactly N(0, h^-1). ``distort``: that robot's map has its first three landmarks moved
    by ``shift`` m (a map bent by a wrong re-localization)."""
    world = rng.uniform(0, 6, (N_LANDMARKS, 2))
    n = 2 * N_LANDMARKS
    cms = {}
    for r, f in FRAMES.items():
        m = rng.normal(size=(n, n))
        cov = (m @ m.T / n + np.eye(n)) * sigma**2
        truth = f.transformTo(world.T).T
        mean = truth.reshape(-1) + np.linalg.cholesky(cov) @ rng.normal(size=n)
        mean = mean.reshape(-1, 2)
        if r == distort:
            mean[:3] += shift
        cms[r] = Condensed(np.arange(N_LANDMARKS, dtype=np.int64), mean,
                           np.linalg.inv(cov), np.zeros(n), r, 0)
    pairs = np.column_stack([np.arange(N_LANDMARKS)] * 2)
    links = [FrameLink(0, r, pairs, FRAMES[r]) for r in (1, 2, 3)]
    res = solve_neighborhood(cms[0], [cms[1], cms[2], cms[3]], links, k=4)
    return res, cms


def test_residuals_sum_to_the_chi2_of_the_fused_problem():
    """Linear-Gaussian oracle: four maps of the same 10 landmarks in unknown frames. The
    fused solution's residuals sum to a chi2 with (maps - 1) x (2 n - 3) degrees of freedom
    (4 x 2n measurements, 2n landmark and 3 x 3 frame unknowns); over 200 seeds their mean
    is that within 4 standard errors, and each map's dof is 2 n less 3 for a solved frame
    (the owner's is the reference)."""
    sums = []
    for seed in range(200):
        res, cms = _maps(np.random.default_rng(seed))
        r = map_residuals(res, cms)
        assert sorted(r) == [0, 1, 2, 3]
        assert {q: d for q, (_, d) in r.items()} == {
            0: 2 * N_LANDMARKS, 1: 2 * N_LANDMARKS - 3, 2: 2 * N_LANDMARKS - 3,
            3: 2 * N_LANDMARKS - 3}
        sums.append(sum(c for c, _ in r.values()))
    k = 3 * (2 * N_LANDMARKS - 3)
    assert abs(np.mean(sums) - k) < 4 * np.sqrt(2 * k / len(sums)), np.mean(sums)
    # The chi2 shape, not only its mean: the 95th percentile of the sums.
    assert abs(np.quantile(sums, 0.95) - chi2.ppf(0.95, k)) < 0.15 * chi2.ppf(0.95, k)


def test_a_map_with_the_frame_error_left_in_fails():
    """The residual is taken in the robot's own frame: the same solution scored with a
    wrong transform (the mutation of leaving the frame out) is far off its distribution."""
    res, cms = _maps(np.random.default_rng(0))
    good = map_residuals(res, cms)[1][0]
    res.transforms[1] = gtsam.Pose2()
    assert map_residuals(res, cms)[1][0] > 100 * good


@pytest.mark.parametrize("bad", [1, 2, 3])
def test_the_distorted_map_is_the_one_found(bad):
    """One map with three landmarks moved 0.3 m (30 sigma) among three consistent ones:
    found in every one of 20 seeds, whichever robot it is; with no distortion, at most
    two of the 20 seeds flag a map at alpha = 1e-3 (expected: about 0.06)."""
    for seed in range(20):
        res, cms = _maps(np.random.default_rng(100 + seed), distort=bad)
        assert inconsistent_map(res, cms, 1e-3) == bad
    false = sum(inconsistent_map(*_maps(np.random.default_rng(200 + s)), 1e-3) is not None
                for s in range(20))
    assert false <= 2


def test_overconfident_maps_alike_are_not_flagged_but_one_outlier_is():
    """Every map 3x overconfident (its information 9x too large, as unlabeled association
    leaves them): the median variance factor absorbs it, nothing is flagged; a distorted map
    among them still is."""
    def scaled(res_cms):
        res, cms = res_cms
        for c in cms.values():
            c.information[...] *= 9.0
        return res, cms

    for seed in range(10):
        assert inconsistent_map(*scaled(_maps(np.random.default_rng(300 + seed))), 1e-3) is None
        res, cms = scaled(_maps(np.random.default_rng(400 + seed), distort=2, shift=0.6))
        assert inconsistent_map(res, cms, 1e-3) == 2


def test_a_landmark_missing_from_the_solution_is_marginalized_out():
    """A map scored with one of its landmarks absent from the solution: its chi2 is that of
    the marginal of the others (the inverse of the covariance's sub-block), not of the
    information's sub-block (a conditional, too tight)."""
    res, cms = _maps(np.random.default_rng(7))
    cm = cms[2]
    full = map_residuals(res, cms)[2][0]
    k = res.row(2, 0)
    res._row.pop((2, 0))  # landmark 0 of robot 2 absent
    res.members[k] = [m for m in res.members[k] if m != (2, 0)]
    c, d = map_residuals(res, cms)[2]
    t = res.transforms[2]
    c_, s_ = np.cos(t.theta()), np.sin(t.theta())
    rot = np.array([[c_, s_], [-s_, c_]])
    xy = (res.xy[[res.row(2, i) for i in range(1, N_LANDMARKS)]] - [t.x(), t.y()]) @ rot.T
    e = (xy - cm.mean[1:]).reshape(-1)
    marginal = np.linalg.inv(np.linalg.inv(cm.information)[2:, 2:])
    assert c == pytest.approx(float(e @ marginal @ e), rel=1e-9)
    assert c < full and d == 2 * (N_LANDMARKS - 1) - 3


def test_two_maps_decide_nothing():
    """With the owner and one neighbour, which of the two is wrong is undecidable."""
    rng = np.random.default_rng(5)
    res, cms = _maps(rng, distort=1)
    two = solve_neighborhood(cms[0], [cms[1]], [FrameLink(0, 1, np.column_stack(
        [np.arange(N_LANDMARKS)] * 2), FRAMES[1])], k=2)
    assert inconsistent_map(two, {0: cms[0], 1: cms[1]}, 1e-3) is None
