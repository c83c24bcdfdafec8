"""The scorer's correspondence and neighborhood scores against brute-force oracles.

The scorer counts pairs over flat member arrays (sorted keys, compiled); the oracles below are
the literal definitions, loops over every pair, on random reports: members labelled or
not, several members of one robot in one landmark (a report the agents never send, but
the scorer must still count it by the definition), empty landmarks and reports.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.messages import (
    SCHEMA_VERSION,
    Array,
    Metrics,
    NeighborhoodLandmark,
    NeighborhoodMap,
    StepReport,
)
from world_server.scoring import Scorer


def _oracle_counts(scorer: Scorer, report: StepReport) -> tuple[int, int, int]:
    label = scorer.truth_of
    asserted = right = 0
    for nl in report.neighborhood.landmarks():
        ms = nl.members
        for a in range(len(ms)):
            for b in range(a + 1, len(ms)):
                if ms[a][0] != ms[b][0]:
                    asserted += 1
                    ta, tb = label(*ms[a]), label(*ms[b])
                    right += ta is not None and ta == tb
    flat = [m for nl in report.neighborhood.landmarks() for m in nl.members]
    true_pairs = 0
    for a in range(len(flat)):
        for b in range(a + 1, len(flat)):
            ta, tb = label(*flat[a]), label(*flat[b])
            true_pairs += flat[a][0] != flat[b][0] and ta is not None and ta == tb
    return asserted, right, true_pairs


def _oracle_majority_labels(scorer: Scorer, report: StepReport) -> list[int]:
    """Each labelled landmark's truth, one by one: the label most of its labelled members
    carry, a tie to the one that comes first among them."""
    out = []
    for nl in report.neighborhood.landmarks():
        labels = [t for t in (scorer.truth_of(*m) for m in nl.members) if t is not None]
        if labels:
            best = max(labels.count(t) for t in labels)
            out.append(next(t for t in labels if labels.count(t) == best))
    return out


def _random_case(rng: np.random.Generator) -> tuple[Scorer, StepReport]:
    robots, local_ids, truths = int(rng.integers(1, 6)), 12, 8
    landmarks = rng.uniform(0, 10, (truths, 2))
    scorer = Scorer(landmarks, known_start=True)
    for r in range(robots):  # labels: some local ids observed, some never
        for lid in range(local_ids):
            if rng.random() < 0.7:
                scorer.set_label(r, lid, int(rng.integers(0, truths)))
    nls = []
    for _ in range(int(rng.integers(0, 15))):
        k = int(rng.integers(0, 5))
        members = [(int(rng.integers(0, robots)), int(rng.integers(0, local_ids)))
                   for _ in range(k)]
        cov = (float(rng.uniform(0.01, 0.1)), 0.0, 0.0, float(rng.uniform(0.01, 0.1)))
        nls.append(NeighborhoodLandmark(members=members, xy=tuple(rng.uniform(0, 10, 2)),
                                        cov=cov))
    report = StepReport(
        v=SCHEMA_VERSION, robot=0, step=0, metrics=Metrics(), associations=Array.of([], "<i8"),
        local_ids=Array.of([], "<i8"), local_xy=Array.of(np.zeros((0, 2))),
        neighborhood=NeighborhoodMap.of(nls), transforms=[], pose=(0.0, 0.0, 0.0),
    )
    return scorer, report


@pytest.mark.parametrize("seed", range(300))
def test_correspondence_counts_equal_pair_by_pair_definition(seed):
    scorer, report = _random_case(np.random.default_rng(seed))
    assert scorer.correspondence_counts(report) == _oracle_counts(scorer, report)


@pytest.mark.parametrize("seed", range(100))
def test_neighborhood_rmse_uses_the_members_majority_label(seed):
    scorer, report = _random_case(np.random.default_rng(1000 + seed))
    sc = scorer.score(0, report)
    truths = _oracle_majority_labels(scorer, report)
    rows = [nl for nl in report.neighborhood.landmarks()
            if any(scorer.truth_of(*m) is not None for m in nl.members)]
    if not truths:
        assert np.isnan(sc.rmse_neighborhood_m)
        return
    xy = np.array([nl.xy for nl in rows])
    err = xy - scorer.landmarks[truths]  # known_start: no fit
    assert sc.rmse_neighborhood_m == pytest.approx(np.sqrt((err**2).sum(1).mean()), rel=1e-12)


@pytest.mark.parametrize("seed", range(20))
def test_pair_count_equals_brute_force(seed):
    """Packed-key pair counting equals counting equal row pairs one by one, for small
    and negative values (truth -1) and for ranges that need the row-wise fallback."""
    from world_server.scoring import _pair_count

    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 40))
    big = seed % 4 == 0  # columns spanning > 2**62 together: the fallback path
    hi = 2**40 if big else 6
    cols = [rng.integers(-1, 3, n) * (hi if big else 1) + rng.integers(0, 2, n)
            for _ in range(int(rng.integers(1, 4)))]
    rows = list(zip(*[c.tolist() for c in cols], strict=True))
    brute = sum(rows[i] == rows[j] for i in range(n) for j in range(i + 1, n))
    assert _pair_count(*cols) == brute


@pytest.mark.parametrize("seed", range(60))
def test_compiled_correspondence_counts_equal_the_numpy_pair_counts(seed):
    """The compiled counts (ranked columns, packed keys) against the numpy pair counts
    they replaced, on members whose robot ids and labels span any int64 (a report's
    values are the agents' word: ranks keep the keys small whatever they are)."""
    from world_server import scoring_kernels
    from world_server.scoring import _pair_count

    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 200))
    spread = [1, 2**20, 2**40, 2**61][seed % 4]
    landmark = np.sort(rng.integers(0, max(1, n // 2), n)).astype(np.int64)
    robot = rng.integers(-3, 4, n).astype(np.int64) * spread
    truth = np.where(rng.random(n) < 0.3, -1, rng.integers(0, 5, n) * spread).astype(np.int64)
    lab = truth >= 0
    lm, rb, tr = landmark[lab], robot[lab], truth[lab]
    want = (_pair_count(landmark) - _pair_count(landmark, robot),
            _pair_count(lm, tr) - _pair_count(lm, tr, rb),
            _pair_count(tr) - _pair_count(tr, rb))
    assert tuple(scoring_kernels.correspondence_counts(landmark, robot, truth)) == want


@pytest.mark.parametrize("seed", range(60))
def test_rigid_fit_is_the_procrustes_solution(seed):
    """The closed-form fit against the SVD solution of the same least squares (Umeyama,
    no reflection), noisy and exact, few and many points."""
    from world_server.scoring import rigid_fit

    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 60))
    src = rng.normal(0, 20, (n, 2))
    th = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    dst = src @ rot.T + rng.normal(0, 50, 2) + rng.normal(0, [0.0, 0.05, 3.0][seed % 3], (n, 2))
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - ms).T @ (dst - md))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r_svd = vt.T @ np.diag([1.0, d]) @ u.T
    r, t = rigid_fit(src, dst)
    assert r == pytest.approx(r_svd, abs=1e-9)
    assert t == pytest.approx(md - r_svd @ ms, abs=1e-7)
    if seed % 3 == 0:  # exact data: the true transform back
        assert r == pytest.approx(rot, abs=1e-12)


def _frame_case(rng, known_start: bool, broken: bool, truths=None):
    """Robot 0's local map: 8 true landmarks seen from a random frame, with 2 cm noise; its
    neighborhood the same landmarks, half of them shifted 5 m by a wrong match when
    ``broken``. ``truths``: the truth label of each local landmark (default: its own)."""
    landmarks = rng.uniform(0, 20, (8, 2))
    th, t = rng.uniform(-np.pi, np.pi), rng.uniform(-10, 10, 2)
    if known_start:
        th, t = 0.0, np.zeros(2)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    local = (landmarks - t) @ rot + rng.normal(0, 0.02, (8, 2))  # world -> own frame
    nb_xy = local.copy()
    if broken:
        nb_xy[4:] += 5.0
    scorer = Scorer(landmarks, known_start=known_start)
    truths = list(range(8)) if truths is None else truths
    for i in range(8):
        scorer.set_label(0, i, int(truths[i]))
    nls = [NeighborhoodLandmark(members=[(0, i)], xy=tuple(nb_xy[i]), cov=(1e-4, 0, 0, 1e-4))
           for i in range(8)]
    report = StepReport(
        v=SCHEMA_VERSION, robot=0, step=0, metrics=Metrics(),
        associations=Array.of([], "<i8"), local_ids=Array.of(np.arange(8), "<i8"),
        local_xy=Array.of(local), neighborhood=NeighborhoodMap.of(nls), transforms=[],
        pose=(0.0, 0.0, 0.0),
    )
    return scorer, report, landmarks, local, nb_xy


def _best_fit_rmse(src: np.ndarray, dst: np.ndarray) -> float:
    """The smallest RMSE of a rigid 2D map of src onto dst, by numerical minimization over
    (theta, tx, ty) from 8 starting angles (independent of the closed form)."""
    from scipy.optimize import minimize

    def cost(p):
        c, s_ = np.cos(p[0]), np.sin(p[0])
        e = src @ np.array([[c, s_], [-s_, c]]) + p[1:] - dst
        return float((e**2).sum(1).mean())

    best = min((minimize(cost, [a, 0.0, 0.0], method="BFGS", options={"gtol": 1e-12})
                for a in np.linspace(-np.pi, np.pi, 8, endpoint=False)), key=lambda r: r.fun)
    return float(np.sqrt(best.fun))


@pytest.mark.parametrize("seed", range(10))
def test_local_map_is_scored_in_its_own_rigid_fit(seed):
    """A neighborhood broken by a wrong match does not show as a broken local map: the local
    RMSE is the local map's best rigid fit (numerical minimization as the oracle), while
    the robot's frame (transform) stays the neighborhood's fit."""
    from world_server.scoring import pose_of, rigid_fit

    rng = np.random.default_rng(seed)
    scorer, report, landmarks, local, nb_xy = _frame_case(rng, known_start=False, broken=True)
    sc = scorer.score(0, report)
    assert sc.rmse_local_m == pytest.approx(_best_fit_rmse(local, landmarks), rel=1e-5)
    assert sc.rmse_local_m < 0.05 < 1.0 < sc.rmse_neighborhood_m
    assert sc.transform == pytest.approx(pose_of(*rigid_fit(nb_xy, landmarks)))
    assert sc.local_transform == pytest.approx(pose_of(*rigid_fit(local, landmarks)))


@pytest.mark.parametrize("seed", range(5))
def test_a_local_map_of_two_distinct_truths_is_scored_in_the_neighborhoods_fit(seed):
    """Fewer than three distinct truths fix no frame of their own (here 8 landmarks, all
    labelled 0 or 1): the local map is scored in the neighborhood's transform."""
    rng = np.random.default_rng(50 + seed)
    truths = [0, 1] * 4
    scorer, report, landmarks, local, _ = _frame_case(rng, False, True, truths=truths)
    sc = scorer.score(0, report)
    assert sc.local_transform == sc.transform
    x, y, th = sc.transform
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    err = local @ rot.T + [x, y] - landmarks[truths]
    assert sc.rmse_local_m == pytest.approx(np.sqrt((err**2).sum(1).mean()), rel=1e-9)


def test_known_start_scores_the_local_map_without_a_fit():
    rng = np.random.default_rng(5)
    scorer, report, landmarks, local, _ = _frame_case(rng, known_start=True, broken=True)
    sc = scorer.score(0, report)
    assert sc.alignment == "known_start"
    assert sc.rmse_local_m == pytest.approx(
        np.sqrt(((local - landmarks) ** 2).sum(1).mean()), rel=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_centralized_checkpoint_is_the_qr_batch_optimum(seed):
    """Each checkpoint (Cholesky first, warm started from the one before, stopped at
    gtsam's default tolerance) ends where a plain QR batch solve of the graph so far ends
    from the first guesses at a tolerance of 1e-10: the same error within 1e-7 (relative)
    and the same landmarks within 0.1 mm (seeds 0-7 measured at most 3.6e-9 and 0.010 mm);
    the final solve is the last checkpoint."""
    import gtsam

    from common import config as cfgmod
    from world_server.scoring import CentralizedReference
    from world_server.world import World

    cfg = cfgmod.load(None, {"run.steps": 30, "run.seed": seed})
    world = World(cfg)
    ref = CentralizedReference(world.scenario.starts, cfg.agent.prior_sigma_xy,
                               cfg.agent.prior_sigma_theta)
    params = gtsam.LevenbergMarquardtParams()
    params.setLinearSolverType("MULTIFRONTAL_QR")
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-10)
    checked = 0
    for _ in range(cfg.run.steps):
        ws = world.step()
        for r in range(cfg.robots.count):
            ref.add(r, ws.step, ws.odometry[r], ws.measurements[r], ws.truth_ids[r],
                    cfg.sensing.sigma_bearing, cfg.sensing.sigma_range)
        if ws.step % 10 != 9:
            continue
        est = ref.checkpoint()
        qr = gtsam.LevenbergMarquardtOptimizer(ref.graph, ref.values, params).optimize()
        assert ref.graph.error(est) == pytest.approx(ref.graph.error(qr), rel=1e-7)
        a, b = ref.landmarks(est), ref.landmarks(qr)
        assert a.keys() == b.keys() and a
        assert max(float(np.abs(a[t] - b[t]).max()) for t in a) < 1e-4
        checked += 1
    assert checked == 3
    assert ref.solve() is ref.estimate


@pytest.mark.parametrize("progress, solvers", [
    (True, ["MULTIFRONTAL_CHOLESKY"]),
    (False, ["MULTIFRONTAL_CHOLESKY", "MULTIFRONTAL_QR"]),
])
def test_qr_only_where_cholesky_gave_up_without_progress(progress, solvers):
    """A Cholesky solve that ends at LM's largest lambda is converged when it lowered the
    error (how the paper_50 checkpoints end); one that gave up where it started is solved
    again with QR."""
    import gtsam

    from common import config as cfgmod
    from world_server.scoring import CentralizedReference
    from world_server.world import World

    cfg = cfgmod.load(None, {"run.steps": 10})
    world = World(cfg)
    ref = CentralizedReference(world.scenario.starts, cfg.agent.prior_sigma_xy,
                               cfg.agent.prior_sigma_theta)
    for _ in range(cfg.run.steps):
        ws = world.step()
        for r in range(cfg.robots.count):
            ref.add(r, ws.step, ws.odometry[r], ws.measurements[r], ws.truth_ids[r],
                    cfg.sensing.sigma_bearing, cfg.sensing.sigma_range)
    upper = gtsam.LevenbergMarquardtParams().getlambdaUpperBound()
    start = gtsam.Values(ref.values)
    used = []
    real = ref._lm

    class GaveUp:
        """The real solve, reported as ended at the largest lambda (and, without progress,
        at its start)."""

        def __init__(self, opt, init):
            self.opt, self.init = opt, init

        def iterations(self):
            return self.opt.iterations()

        def lambda_(self):
            return upper

        def error(self):
            return self.opt.error() if progress else ref.graph.error(self.init)

        def values(self):
            return self.opt.values() if progress else self.init

    def lm(solver, init):
        used.append(solver)
        opt, initial = real(solver, init)
        return (GaveUp(opt, init) if solver == "MULTIFRONTAL_CHOLESKY" else opt), initial

    ref._lm = lm
    est = ref._batch(start)
    assert used == solvers
    qr = real("MULTIFRONTAL_QR", start)[0].values()
    assert ref.graph.error(est) == pytest.approx(ref.graph.error(qr), rel=1e-7)


def test_scoring_shortcuts_equal_numpy_bit_for_bit():
    """The scorer's cheap forms of ``np.unique(v).size >= 3`` and of an RMSE from squared
    components give numpy's own answers, exactly, over many random inputs."""
    from world_server.scoring import _distinct_at_least_three, _rms

    rng = np.random.default_rng(7)
    for _ in range(2000):
        v = rng.integers(0, rng.integers(1, 5), size=rng.integers(0, 8))
        assert _distinct_at_least_three(v) == (np.unique(v).size >= 3)
        sq = rng.random((int(rng.integers(1, 40)), 2)) ** 2
        assert _rms(sq) == float(np.sqrt(np.mean(np.sum(sq, axis=1))))


def _centralized_from_raw(cfg) -> dict[int, np.ndarray]:
    """The centralized optimum built here from the world's raw data alone, as the docs state
    it (docs/experiments.md, "How runs are scored"): every robot's pose per step, robot 0's
    start held by the agents' prior and every other start by a loose one (100 m, pi rad)
    unless ``agent.known_start``; each odometry a between factor with its own sigmas; each
    detection a bearing-range factor to its true landmark with ``sensing.sigma_bearing`` and
    ``sigma_range`` (with ``sigma_range_per_m`` k: sqrt(sigma_range^2 + (k z_range)^2) of
    its measured range; Huber at ``agent.robust_kernel`` if set); solved by QR
    Levenberg-Marquardt to 1e-10 from dead reckoning. Truth id -> xy (world frame)."""
    import gtsam

    from world_server.world import World

    world = World(cfg)
    starts = np.asarray(world.scenario.starts, float)
    graph, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
    a = cfg.agent
    tight = gtsam.noiseModel.Diagonal.Sigmas(
        np.array([a.prior_sigma_xy, a.prior_sigma_xy, a.prior_sigma_theta]))
    loose = gtsam.noiseModel.Diagonal.Sigmas(np.array([100.0, 100.0, np.pi]))
    def meas(z_range: float):
        sr = cfg.sensing.sigma_range
        if cfg.sensing.sigma_range_per_m is not None:
            sr = float(np.hypot(sr, cfg.sensing.sigma_range_per_m * z_range))
        m = gtsam.noiseModel.Diagonal.Sigmas(np.array([cfg.sensing.sigma_bearing, sr]))
        if a.robust_kernel is not None:
            m = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(a.robust_kernel), m)
        return m
    x = lambda r, k: gtsam.symbol("p", r * 100_000 + k)  # noqa: E731
    lm = lambda t: gtsam.symbol("m", t)  # noqa: E731
    pose: dict[int, gtsam.Pose2] = {}
    for _ in range(cfg.run.steps):
        ws = world.step()
        for r in range(cfg.robots.count):
            k = ws.step
            if r not in pose:
                pose[r] = gtsam.Pose2(*starts[r])
                graph.add(gtsam.PriorFactorPose2(
                    x(r, k), pose[r], tight if r == 0 or a.known_start else loose))
            else:
                o = ws.odometry[r]
                u = gtsam.Pose2(o.dx, o.dy, o.dtheta)
                graph.add(gtsam.BetweenFactorPose2(
                    x(r, k - 1), x(r, k), u, gtsam.noiseModel.Diagonal.Sigmas(
                        np.array([o.sigma_xy, o.sigma_xy, o.sigma_theta]))))
                pose[r] = pose[r].compose(u)
            init.insert(x(r, k), pose[r])
            for (b, rng), t in zip(np.asarray(ws.measurements[r]), ws.truth_ids[r],
                                   strict=True):
                if not init.exists(lm(int(t))):
                    init.insert(lm(int(t)), pose[r].transformFrom(
                        np.array([rng * np.cos(b), rng * np.sin(b)])))
                graph.add(gtsam.BearingRangeFactor2D(x(r, k), lm(int(t)), gtsam.Rot2(b),
                                                     rng, meas(rng)))
    params = gtsam.LevenbergMarquardtParams()
    params.setLinearSolverType("MULTIFRONTAL_QR")
    params.setMaxIterations(200)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-10)
    est = gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize()
    return {int(gtsam.Symbol(key).index()): np.asarray(est.atPoint2(key))
            for key in est.keys() if gtsam.Symbol(key).chr() == ord("m")}


@pytest.mark.parametrize("seed, known_start, per_m", [(0, False, None), (1, False, None),
                                                      (2, True, None), (3, False, 0.04)])
def test_centralized_rmse_is_that_of_a_graph_built_from_the_raw_measurements(
        tmp_path, seed, known_start, per_m):
    """A whole run's centralized RMSE (summary.json) equals the RMSE of the optimum of a
    graph this test builds from the world's raw data (:func:`_centralized_from_raw`), not
    from the reference's own graph: the reference's noise models, gauge and associations
    are held, not only its solver. Measured within 5e-8 m (the reference stops at gtsam's
    default tolerance); with the bearing and range sigmas swapped in the reference its RMSE
    is 0.04 m off. Also with a range noise that grows with range (``per_m``)."""
    from common import config as cfgmod
    from ddfsim.runner import run_memory
    from world_server.scoring import landmark_rmse
    from world_server.world import World

    cfg = cfgmod.load(None, {"run.steps": 30, "run.seed": seed,
                             "agent.known_start": known_start,
                             "sensing.sigma_range_per_m": per_m})
    summary = run_memory(cfg, tmp_path / "run")
    truth = np.asarray(World(cfg).scenario.landmarks, float)
    oracle = landmark_rmse(_centralized_from_raw(cfg), truth, fit=not known_start)
    assert summary["landmark_rmse_m"]["centralized"] == pytest.approx(oracle, abs=1e-6)


def _nees_report(rng, n: int, start, scale: float = 1.0):
    """A robot whose neighborhood holds ``n`` landmarks, each estimate drawn from a
    Gaussian about the truth in the robot's own frame (placed at ``start`` in the world)
    with a random covariance P; the report states ``P / scale``. (Scorer, report)."""
    landmarks = rng.uniform(-30, 30, (n, 2))
    x, y, th = start
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    own = (landmarks - [x, y]) @ rot  # world -> own frame
    nls = []
    for i in range(n):
        a = rng.normal(0, 0.05, (2, 2))
        p = a @ a.T + np.diag(rng.uniform(1e-4, 4e-3, 2))
        est = rng.multivariate_normal(own[i], p)
        q = p / scale
        nls.append(NeighborhoodLandmark(members=[(0, i)], xy=tuple(est),
                                        cov=(q[0, 0], q[0, 1], q[1, 0], q[1, 1])))
    scorer = Scorer(landmarks, known_start=False, starts=np.array([start]))
    for i in range(n):
        scorer.set_label(0, i, i)
    report = StepReport(
        v=SCHEMA_VERSION, robot=0, step=0, metrics=Metrics(),
        associations=Array.of([], "<i8"), local_ids=Array.of(np.arange(n), "<i8"),
        local_xy=Array.of(np.array([nl.xy for nl in nls])),
        neighborhood=NeighborhoodMap.of(nls), transforms=[], pose=(0.0, 0.0, 0.0))
    return scorer, report


@pytest.mark.parametrize("scale, consistent", [(1.0, True), (3.0, False), (1 / 3, False)])
def test_nees_of_a_linear_gaussian_map_is_two_within_its_band(scale, consistent):
    """Estimates drawn from exactly the Gaussian the map reports, in a frame placed
    anywhere in the world: over 40 seeds x 25 landmarks the pooled NEES falls in its 95 %
    chi-square band about 2.0 (the oracle: each e' P^-1 e is chi2(2)), and a map that
    states a third of its covariance (overconfident), or three times it, falls outside."""
    from world_server.scoring import nees_band

    total, count = 0.0, 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        start = (rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-np.pi, np.pi))
        scorer, report = _nees_report(rng, 25, start, scale)
        sc = scorer.score(0, report)
        assert sc.nees_landmarks == 25
        total += sc.nees_neighborhood * sc.nees_landmarks
        count += sc.nees_landmarks
    lo, hi = nees_band(count)
    assert lo < 2.0 < hi and hi - lo < 0.4
    assert (lo <= total / count <= hi) == consistent, (total / count, lo, hi)


def test_nees_needs_the_true_start_not_a_fit():
    """The same consistent map scored with a start off by 0.3 m: a fit would hide it, the
    NEES (truth placed by the start the scorer is given) does not; without starts, none."""
    rng = np.random.default_rng(7)
    start = (10.0, -4.0, 0.7)
    scorer, report = _nees_report(rng, 25, start)
    good = scorer.score(0, report).nees_neighborhood
    scorer.starts = np.array([(10.3, -4.0, 0.7)])
    off = scorer.score(0, report)
    assert good < 5.0 < off.nees_neighborhood
    scorer.starts = None
    assert np.isnan(scorer.score(0, report).nees_neighborhood)


def _condensed_case(rng, n: int, start, scale: float = 1.0):
    """A robot's own condensed map of ``n`` landmarks whose mean is drawn from the very
    Gaussian it states (information ``H``, in the robot's frame placed at ``start``),
    written as a linearization point off the mean and the information vector; the map
    states ``H * scale``. (Scorer, CondensedMap)."""
    from common.messages import CondensedMap, pack_upper

    landmarks = rng.uniform(-30, 30, (n, 2))
    x, y, th = start
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    own = ((landmarks - [x, y]) @ rot).reshape(-1)
    a = rng.normal(0, 1.0, (2 * n, 2 * n))
    cov = 0.002 * (a @ a.T / (2 * n) + np.eye(2 * n))  # correlated landmarks
    mean = rng.multivariate_normal(own, cov)
    lin = mean + rng.normal(0, 0.05, 2 * n)
    h = np.linalg.inv(cov) * scale
    eta = h @ (mean - lin)  # mean = lin + H^-1 eta, whatever the scale
    cm = CondensedMap(robot=0, version=9, landmark_ids=Array.of(np.arange(n), "<i8"),
                      lin_point=Array.of(lin.reshape(n, 2)),
                      information_upper=Array.of(pack_upper(h)),
                      information_vector=Array.of(eta))
    scorer = Scorer(landmarks, known_start=False, starts=np.array([start]))
    for i in range(n):
        scorer.set_label(0, i, i)
    return scorer, cm


@pytest.mark.parametrize("scale, consistent", [(1.0, True), (3.0, False), (1 / 3, False)])
def test_local_nees_of_a_condensed_map_drawn_from_its_gaussian_is_two(scale, consistent):
    """A robot's own condensed map (information form, correlated landmarks, linearized
    off its mean) whose mean is drawn from the Gaussian it states: its NEES (marginal 2x2
    blocks of H^-1, the truth placed by the true start) pooled over 40 seeds x 20
    landmarks is in its 95 % band; three times (a third of) the information is not."""
    from world_server.scoring import nees_band

    total, count = 0.0, 0
    for seed in range(40):
        rng = np.random.default_rng(100 + seed)
        start = (rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-np.pi, np.pi))
        scorer, cm = _condensed_case(rng, 20, start, scale)
        value, n = scorer.condensed_nees(0, cm)
        assert n == 20
        total += value * n
        count += n
    lo, hi = nees_band(count)
    assert (lo <= total / count <= hi) == consistent, (total / count, lo, hi)
