"""Run outputs, written by the world process: it alone knows truth and scores.

Files in the run folder:

- ``config.yaml``: the resolved config.
- ``metrics.csv``: one row per step and robot (columns: :data:`METRIC_COLUMNS`).
- ``summary.json``: run-level results (see :meth:`Recorder.finish`).
- ``final_estimates.json``: per robot, its final neighborhood landmarks (members, [x, y]
  in its own frame, full precision) and the frame transform to the world used to score it.
  Only estimates: two runs of one seed give identical files whatever the mode.

Extra sinks (the Rerun recording) get every step through ``sinks``.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections import deque
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from common import config as cfgmod
from common.atomic import OutputError, write_atomic
from common.config import Config
from common.messages import StepReport
from world_server import scoring_kernels
from world_server.central_process import InlineCentral, ProcessCentral
from world_server.scoring import Scorer, landmark_rmse, nees_band

METRIC_COLUMNS = [
    "step",
    "robot",
    "local_landmarks",
    "neighborhood_robots",
    "neighborhood_landmarks",
    "correspondences",
    "neighborhood_iterations",
    "neighborhood_time_s",
    "local_time_s",
    "condense_time_s",
    "bytes_in",
    "messages_in",
    "cache_size",
    "rmse_local_m",
    "rmse_neighborhood_m",
    "nees_neighborhood",
    "rmse_centralized_m",
]


_CENTRAL_COLUMN = METRIC_COLUMNS.index("rmse_centralized_m")


class Sink(Protocol):
    def record_step(self, ws, reports: dict[int, StepReport], scores: dict, rows: list) -> None: ...

    def finish(self, summary: dict) -> None: ...


def _finite(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def _mean(xs) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.mean(xs)) if xs else float("nan")


def _pooled_nees(name: str, scores: dict[int, tuple[float, int]],
                 extra: dict[int, dict] | None = None) -> dict[str, Any]:
    """Summary entries of one NEES (own frame, truth placed by the true start) from each
    robot's ``(mean NEES, landmarks)``: ``name`` pooled over every robot's landmarks,
    ``name_band_95`` its 95 % band, ``name_per_robot`` each robot's with its band (and
    ``extra[robot]``'s entries)."""
    per, total, n = {}, 0.0, 0
    for r, (value, count) in sorted(scores.items()):
        per[str(r)] = {"nees": _finite(value), "landmarks": count, **(extra or {}).get(r, {}),
                       "band_95": [_finite(v) for v in nees_band(count)]}
        if count:
            total += value * count
            n += count
    return {name: _finite(total / n) if n else None,
            f"{name}_band_95": [_finite(v) for v in nees_band(n)],
            f"{name}_per_robot": per}


def _spread(by_robot: dict[int, float | None]) -> dict[str, Any]:
    """Median, worst (and whose) and the count over 1 m of the robots' final RMSEs (m)."""
    ok = {r: v for r, v in by_robot.items() if v is not None and math.isfinite(v)}
    if not ok:
        return {"median_m": None, "worst_m": None, "worst_robot": None, "robots_over_1m": 0}
    worst = max(ok, key=lambda r: (ok[r], -r))
    return {
        "median_m": float(np.median(list(ok.values()))),
        "worst_m": float(ok[worst]),
        "worst_robot": int(worst),
        "robots_over_1m": int(sum(v > 1.0 for v in ok.values())),
    }


class Recorder:
    """Scores each step and writes the run folder.

    ``centralized_every``: steps between per-step centralized RMSE rows (the final batch
    solve always runs); 0 = only at the end; None (default) = ``cfg.run.centralized_every``.
    ``central_process``: keep the centralized reference in a child process
    (:class:`~world_server.central_process.ProcessCentral`), so its updates overlap the
    agents' steps; the sinks' step then waits for its RMSE, and the steps after it wait
    behind it. The numbers are the same either way.

    metrics.csv gets each step's rows as soon as they are scored, flushed (a killed world
    keeps every finished step), their centralized RMSE column empty; :meth:`finish` (and
    :meth:`abort`) then write the table again with every centralized RMSE known by then
    filled in, streaming it through a temporary file that is renamed over it (memory: one
    number per checkpoint, not the table).
    """

    def __init__(
        self,
        cfg: Config,
        out_dir: Path,
        world,
        mode: str,
        centralized_every: int | None = None,
        sinks: list[Sink] | None = None,
        central_process: bool = False,
    ) -> None:
        self.cfg = cfg
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.mode = mode
        self.world = world
        scen = world.scenario
        self.truth = np.asarray(scen.landmarks, float)
        self.scorer = Scorer(self.truth, cfg.agent.known_start,
                             np.asarray(scen.starts, float))
        scoring_kernels.warm_up()  # compiled (or loaded) here, not inside the first step
        # Centralized RMSE is scored like the agents': rigid fit unless frames are known.
        self._fit = not cfg.agent.known_start
        self.central = (ProcessCentral if central_process else InlineCentral)(
            np.asarray(scen.starts, float), cfg.agent.prior_sigma_xy,
            cfg.agent.prior_sigma_theta, cfg.agent.robust_kernel, cfg.agent.known_start,
            self.truth, self._fit,
            (cfg.sensing.sigma_bearing, cfg.sensing.sigma_range, cfg.sensing.sigma_range_per_m),
        )
        self._own_maps: dict[int, Any] = {}  # robot -> its newest own CondensedMap
        # Steps scored but not yet written: (step, checkpoint?, rows, sink arguments).
        self._unwritten: deque[tuple[int, bool, list, tuple]] = deque()
        self.centralized_every = (
            cfg.run.centralized_every if centralized_every is None else int(centralized_every)
        )
        self.sinks = list(sinks or [])
        self.extra: dict[str, Any] = {}
        cfgmod.dump(cfg, self.out / "config.yaml")
        self._csv_file = open(self.out / "metrics.csv", "w", newline="")  # noqa: SIM115
        self._csv = csv.writer(self._csv_file)
        self._csv.writerow(METRIC_COLUMNS)
        self._central_rmse: dict[int, str] = {}  # checkpoint step -> its centralized RMSE
        self.last_reports: dict[int, StepReport] = {}
        self.neighborhood_times: list[float] = []
        self.steps = 0
        # Truth ids of every landmark some robot has detected so far: what a map could cover.
        self._observed: set[int] = set()

    def own_map(self, robot: int, cm) -> None:
        """The newest condensed map ``robot`` sent of itself (its local map with the poses
        marginalized): the summary's local NEES is of the last one each robot sent."""
        prev = self._own_maps.get(robot)
        if prev is None or cm.version >= prev.version:
            self._own_maps[robot] = cm

    def record_step(self, ws, reports: dict[int, StepReport], inbound: dict, live: set) -> None:
        """Score one step's reports and append the metrics rows."""
        cfg = self.cfg
        for rid in live:  # a dead robot's detections reach no one: they count for nothing
            self._observed.update(int(t) for t in np.unique(ws.truth_ids[rid]) if t >= 0)
        self.central.add_step(ws.step, [
            (rid, ws.odometry[rid], ws.measurements[rid], ws.truth_ids[rid])
            for rid in range(cfg.robots.count)
        ])
        last = ws.step == cfg.run.steps - 1
        # The reference is only read every centralized_every steps: it is brought up to
        # date then (per step it cost 0.2 s a step at 50 robots).
        checkpoint = bool(self.centralized_every) and (
            ws.step % self.centralized_every == 0 or last)
        if checkpoint:
            self.central.request(ws.step)
        scores = {}
        rows = []
        for rid in sorted(reports):
            rep = reports[rid]
            self.scorer.observe(rid, ws.truth_ids[rid], rep)
        for rid in sorted(reports):
            rep = reports[rid]
            if rep.frame_step == ws.step and rep.frame_step:
                # Its frame begins here (it started over): the true pose is that frame's.
                self.scorer.frame_poses[(rid, ws.step)] = tuple(
                    float(v) for v in ws.poses[rid])
            sc = self.scorer.score(rid, rep)
            scores[rid] = sc
            m = rep.metrics
            nbytes, nmsgs = inbound.get(rid, (0, 0))
            row = [
                ws.step,
                rid,
                m.local_landmarks,
                m.neighborhood_robots,
                m.neighborhood_landmarks,
                m.correspondences,
                m.neighborhood_iterations,
                f"{m.neighborhood_time_s:.6f}",
                f"{m.local_time_s:.6f}",
                f"{m.condense_time_s:.6f}",
                nbytes,
                nmsgs,
                m.cache_size,
                _fmt(sc.rmse_local_m),
                _fmt(sc.rmse_neighborhood_m),
                _fmt(sc.nees_neighborhood),
                "",  # rmse_centralized_m: filled in at a checkpoint by _write
            ]
            rows.append(row)
            if m.neighborhood_time_s > 0:
                self.neighborhood_times.append(m.neighborhood_time_s)
            self.last_reports[rid] = rep
        self.steps = ws.step + 1
        self._append_csv(rows)
        self._unwritten.append((ws.step, checkpoint, rows, (ws, reports, scores)))
        self._write(wait=False)

    def _append_csv(self, rows: list[list]) -> None:
        """Rows to metrics.csv now, on disk at once (a killed world keeps every step)."""
        try:
            self._csv.writerows(rows)
            self._csv_file.flush()
        except OSError as exc:
            raise OutputError(f"{self.out / 'metrics.csv'}: cannot write: "
                              f"{exc.strerror or exc}") from None

    def _rewrite_csv(self) -> None:
        """metrics.csv again with every centralized RMSE known now: read back row by row,
        written to a temporary file in the same folder, fsynced and renamed over it."""
        if not self._central_rmse:
            return
        path = self.out / "metrics.csv"
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with open(path, newline="") as src, open(tmp, "w", newline="") as dst:
                reader, writer = csv.reader(src), csv.writer(dst)
                writer.writerow(next(reader))
                for row in reader:
                    rmse = self._central_rmse.get(int(row[0]))
                    if rmse is not None:
                        row[_CENTRAL_COLUMN] = rmse
                    writer.writerow(row)
                dst.flush()
                os.fsync(dst.fileno())
            os.replace(tmp, path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise OutputError(f"{path}: cannot write: {exc.strerror or exc}") from None

    def _write(self, wait: bool, blank: bool = False) -> None:
        """Give the sinks the scored steps whose centralized RMSE is known, in step order
        (with ``wait``, all of them: at the end of the run; with ``blank``, all of them now,
        an unanswered checkpoint's centralized RMSE left empty); the RMSE goes into the
        rows kept for metrics.csv's final rewrite."""
        while self._unwritten:
            step, checkpoint, rows, sink_args = self._unwritten[0]
            if checkpoint:
                c_rmse = self.central.take(step, wait=wait)
                if c_rmse is None and not blank:
                    return
                for row in rows:
                    row[_CENTRAL_COLUMN] = _fmt(c_rmse)
                if c_rmse is not None:
                    self._central_rmse[step] = _fmt(c_rmse)
            self._unwritten.popleft()
            for sink in self.sinks:
                sink.record_step(*sink_args, rows)

    def abort(self) -> None:
        """A run that ends without :meth:`finish` (an error, an interrupt): write every
        scored step now, so metrics.csv and the sinks keep them, and stop the reference."""
        try:
            self._write(wait=False, blank=True)
        finally:
            self._csv_file.close()
            # Nothing more is read from the reference: its queued updates are not waited
            # for (they held up the exit of a world whose router was gone by about 1 s).
            self.central.close(drain=False)
        self._rewrite_csv()

    def finish(self, counters, dead_since: dict[int, int], wall_s: float, setup_s: float) -> dict:
        """Final centralized solve, summary.json and final_estimates.json."""
        self._write(wait=True)
        self._csv_file.close()
        self._rewrite_csv()
        central = self.central.solve()
        self.central.close()
        c_rmse = landmark_rmse(central, self.truth, fit=self._fit)
        # Centralized error restricted to each robot's final neighborhood landmarks.
        per_robot_c = []
        coverage: dict[int, tuple[int, int, int]] = {}  # robot -> (local, neighborhood, step)
        final: dict[str, Any] = {"robots": {}}
        for rid, rep in sorted(self.last_reports.items()):
            sc = self.scorer.last.get(rid)
            truths = set()
            landmarks = rep.neighborhood.landmarks()
            for nl in landmarks:
                for r, lid in nl.members:
                    t = self.scorer.truth_of(r, lid)
                    if t is not None:
                        truths.add(t)
                        break
            sub = {t: central[t] for t in truths if t in central}
            per_robot_c.append(landmark_rmse(sub, self.truth, fit=self._fit))
            own = {self.scorer.truth_of(rid, int(lid))
                   for lid in rep.local_ids.numpy(check=False).tolist()} - {None}
            coverage[rid] = (len(own), len(truths), rep.step)
            final["robots"][str(rid)] = {
                "step": rep.step,
                "frame_to_world": list(sc.transform) if sc else None,
                "alignment": sc.alignment if sc else "none",
                "landmarks": [
                    {"members": [list(m) for m in nl.members], "xy": list(nl.xy)}
                    for nl in landmarks
                ],
                "transforms": [list(t) for t in rep.transforms],
            }
        last = [self.scorer.last[r] for r in sorted(self.scorer.last)]
        cp, cr = self.scorer.correspondence_scores()
        lp, lr = self.scorer.association_scores()
        times = np.asarray(self.neighborhood_times) if self.neighborhood_times else np.zeros(1)
        summary = {
            "robots": self.cfg.robots.count,
            "steps": self.steps,
            "seed": self.cfg.run.seed,
            "mode": self.mode,
            "wall_s": wall_s,
            "setup_s": setup_s,
            "association": self.cfg.association.mode,
            "alignment": last[0].alignment if last else "none",
            "landmark_rmse_m": {
                "local": _finite(_mean(s.rmse_local_m for s in last)),
                "neighborhood": _finite(_mean(s.rmse_neighborhood_m for s in last)),
                "centralized": _finite(c_rmse),
                "centralized_on_neighborhood": _finite(_mean(per_robot_c)),
            },
            # The mean over robots hides a few broken ones (one chance alignment can put a
            # robot tens of metres off): the median and the count over 1 m show them.
            "neighborhood_rmse_spread": _spread(
                {r: self.scorer.last[r].rmse_neighborhood_m for r in sorted(self.scorer.last)}
            ),
            # The neighborhood's from the last scores; the local map's from the last own
            # condensed map each robot sent (with its version, the step it was made).
            **_pooled_nees("nees_neighborhood", {
                r: (sc.nees_neighborhood, sc.nees_landmarks)
                for r, sc in self.scorer.last.items()}),
            **_pooled_nees("nees_local", {
                r: self.scorer.condensed_nees(r, cm) for r, cm in self._own_maps.items()},
                {r: {"version": int(cm.version)} for r, cm in self._own_maps.items()}),
            "correspondences": {"precision": cp, "recall": cr},
            "local_association": {"precision": lp, "recall": lr},
            "bytes_delivered": counters.bytes_delivered,
            "messages_delivered": counters.messages_delivered,
            "messages_dropped": counters.messages_dropped,
            "messages_rejected": counters.messages_rejected,
            "messages_no_link": counters.messages_no_link,
            "neighborhood_time_s": {
                "p50": float(np.percentile(times, 50)),
                "p95": float(np.percentile(times, 95)),
                "max": float(times.max()),
            },
            # Matches association.cycle_check dropped, over every robot (last reports).
            "cycle_drops": sum(r.metrics.cycle_drops for r in self.last_reports.values()),
            # Relabel rows applied (agent.reassociate_every; a measurement relabelled twice
            # counts twice), and relabel rows that named no reported measurement (dropped).
            "relabels": self.scorer.relabels,
            "bad_relabels": self.scorer.bad_relabels,
            "dead_robots": sorted(dead_since),
            "dead_since": {str(k): v for k, v in sorted(dead_since.items())},
            # A dead robot's scores are those of its last report (that step, said here).
            "scored_until": {str(k): coverage[k][2] for k in sorted(dead_since)
                             if k in coverage},
            "landmark_coverage": _coverage(coverage, len(self._observed)),
        }
        summary.update(self.extra)
        # The summary last: a folder with a summary.json holds a complete run.
        write_atomic(self.out / "final_estimates.json",
                     json.dumps(final, indent=1, sort_keys=True))
        for sink in self.sinks:
            sink.finish(summary)
        write_atomic(self.out / "summary.json", json.dumps(summary, indent=2))
        return summary


def _coverage(per_robot: dict[int, tuple[int, int, int]], observed: int) -> dict:
    """Landmark coverage: each robot's local and neighborhood map's distinct true landmarks
    over those the team detected in the run (``observed``), and their means. An RMSE over
    fewer landmarks can look better: a map that dropped half the room is shown here."""
    def frac(n: int) -> float | None:
        return n / observed if observed else None

    rows = {str(r): {"local": frac(lo), "neighborhood": frac(nb)}
            for r, (lo, nb, _) in sorted(per_robot.items())}
    def mean(key: str) -> float | None:
        return _finite(_mean(v[key] for v in rows.values() if v[key] is not None))

    return {"observed": observed, "local": mean("local"), "neighborhood": mean("neighborhood"),
            "per_robot": rows}


def _fmt(x: float) -> str:
    return "" if x is None or not math.isfinite(x) else f"{x:.6f}"
