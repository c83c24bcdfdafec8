"""Run 6's final maps fused with every landmark paired by truth: a diagnostic, not a bound.

    python bench/mrclam_fusion_ceiling.py [DATASET_DIR] [--config mrclam.yaml] [--set K=V ...]

Replays run 6 (memory mode, unlabeled unless ``--set association.mode=known``) and, at the
end, takes every robot's own condensed map as the agents left it. Those five maps are then
fused by :func:`robot_agent.neighborhood.solve_neighborhood` three ways, each robot's
neighborhood in its own frame with all five maps:

- ``agents``: what the agents' last refresh produced (the run's own neighborhood RMSE);
- ``truth pairs, copies kept``: every pair of maps linked by the landmarks both hold (the
  scorer's labels: a scoring-side oracle no agent sees), one copy per truth and map paired
  (the one nearest its truth after the map's own rigid fit), the map's other copies of
  that truth (over-split or blended members) left in as landmarks of their own;
- ``truth pairs, copies merged``: the same with each map's copies of one truth tied to the
  paired one first (the map's Gaussian conditioned on their equality, then the copies
  marginalized out: :meth:`robot_agent.condense.Condensed.marginal`).

It answers where an unlabeled neighborhood loses against known association: the local
maps, or the fusion of them. At b836c16 (mean over the robots): agents 0.069 m, copies
kept 0.112 m, copies merged 0.046 m (known association's neighborhood: 0.030 m). The local
maps are those of 39b962c, whose agents' neighborhoods read 0.140 m: the copies were most
of the loss, and ``neighborhood.outvote`` came from that (session 9; a /tmp script of the
same oracle gave 0.112 / 0.047 m there). Landmark RMSE after the scorer's rigid fit, each
neighborhood landmark scored against its members' majority truth. About 5 min.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import sys
import tempfile
from pathlib import Path

import gtsam
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import ddfsim.runner as runner  # noqa: E402
from common import config as cfgmod  # noqa: E402
from ddfsim.cmd_replay import build_world, replay_world  # noqa: E402
from robot_agent.association import FrameLink  # noqa: E402
from robot_agent.condense import Condensed  # noqa: E402
from robot_agent.neighborhood import solve_neighborhood  # noqa: E402
from world_server.scoring import rigid_fit  # noqa: E402


def _capture(dataset: Path, cfg_name: str, sets: list[str]):
    """Replay and return (truth (L, 2), labels robot -> {local id: truth}, agents)."""
    seen: dict = {}

    class Pool(runner.AgentPool):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            seen["pool"] = self

    class Rec(runner.Recorder):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            seen["rec"] = self

    runner.AgentPool, runner.Recorder = Pool, Rec
    cfg = cfgmod.load(cfg_name, cfgmod.parse_set(sets))
    cfg, world = build_world("mrclam", cfg, dataset)
    with tempfile.TemporaryDirectory() as out:
        summary = replay_world("mrclam", dataset, cfg, world, Path(out), rerun_every=10**9)
    scorer = seen["rec"].scorer
    labels = {r: {int(k): int(v) for k, v in scorer._labels.get(r, {}).items()}
              for r in seen["pool"].agents}
    return np.asarray(world.scenario.landmarks), labels, seen["pool"].agents, summary


def _rmse(members, xy, labels, truth) -> float:
    rows, tr = [], []
    for k, ms in enumerate(members):
        labs = [labels[r].get(int(i), -1) for r, i in ms]
        labs = [t for t in labs if t >= 0]
        if labs:
            rows.append(k)
            tr.append(max(labs, key=lambda t: (labs.count(t), -labs.index(t))))
    p, q = np.asarray(xy)[rows], truth[np.asarray(tr)]
    rot, t = rigid_fit(p, q)
    e = p @ rot.T + t - q
    return float(np.sqrt((e * e).sum(1).mean()))


def _paired_copy(cm: Condensed, lab: dict, truth: np.ndarray) -> dict[int, int]:
    """truth -> the map's local id nearest it after the map's own rigid fit."""
    rows = [k for k, i in enumerate(cm.ids.tolist()) if i in lab]
    t = np.array([lab[int(cm.ids[k])] for k in rows])
    rot, tr = rigid_fit(cm.mean[rows], truth[t])
    err = np.linalg.norm(cm.mean[rows] @ rot.T + tr - truth[t], axis=1)
    best: dict[int, tuple[int, float]] = {}
    for k, tt, e in zip(rows, t.tolist(), err.tolist(), strict=True):
        if tt not in best or e < best[tt][1]:
            best[tt] = (int(cm.ids[k]), e)
    return {tt: v[0] for tt, v in best.items()}


def _merge_copies(cm: Condensed, lab: dict, keep: dict[int, int]) -> Condensed:
    """The map conditioned on each copy equal to its truth's paired id, copies marginalized."""
    h, eta = cm.information.copy(), cm.vector.copy()
    row = cm.index
    for lid in cm.ids.tolist():
        t = lab.get(int(lid), -1)
        if t < 0 or keep.get(t) in (None, lid):
            continue
        i, j = row[keep[t]], row[int(lid)]
        a = np.zeros((2, h.shape[0]))
        a[:, 2 * i:2 * i + 2], a[:, 2 * j:2 * j + 2] = np.eye(2), -np.eye(2)
        w = 1e6  # m^-2: the equality, as a stiff prior (1 mm) on the difference
        h += w * a.T @ a
        eta += w * a.T @ (cm.lin_point[j] - cm.lin_point[i])
    return Condensed(cm.ids, cm.lin_point, h, eta, cm.robot, cm.version).marginal(
        sorted(keep.values()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?", default=str(ROOT.parent / "shared/data/mrclam6"))
    ap.add_argument("--config", default="mrclam.yaml")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    args = ap.parse_args()
    truth, labels, agents, summary = _capture(Path(args.dataset), args.config, args.sets)
    maps = {r: a.own for r, a in agents.items() if a.own is not None and a.own.size}
    keep = {r: _paired_copy(cm, labels[r], truth) for r, cm in maps.items()}
    merged = {r: _merge_copies(cm, labels[r], keep[r]) for r, cm in maps.items()}
    print(f"run: neighborhood {summary['landmark_rmse_m']['neighborhood']:.3f} m, "
          f"centralized {summary['landmark_rmse_m']['centralized']:.3f} m")
    print("robot  agents  truth pairs, copies kept  truth pairs, copies merged")
    cols: list[list[float]] = [[], [], []]
    for r in sorted(maps):
        nb = agents[r].neighborhood
        vals = [_rmse(nb.members, nb.xy, labels, truth)]
        for use in (maps, merged):
            links = []
            rs = sorted(use)
            for ia, a in enumerate(rs):
                for b in rs[ia + 1:]:
                    common = sorted(set(keep[a]) & set(keep[b]))
                    if len(common) < 3:
                        continue
                    pa = np.array([use[a].mean[use[a].index[keep[a][t]]] for t in common])
                    pb = np.array([use[b].mean[use[b].index[keep[b][t]]] for t in common])
                    rot, t = rigid_fit(pb, pa)
                    tf = gtsam.Pose2(float(t[0]), float(t[1]), float(np.arctan2(rot[1, 0],
                                                                                rot[0, 0])))
                    pairs = np.array([[keep[a][c], keep[b][c]] for c in common], np.int64)
                    links.append(FrameLink(a, b, pairs, tf))
            res = solve_neighborhood(use[r], [use[o] for o in rs if o != r], links, k=len(rs))
            vals.append(_rmse(res.members, res.xy, labels, truth))
        for c, v in zip(cols, vals, strict=True):
            c.append(v)
        print(f"{r:5d}  {vals[0]:.3f} m  {vals[1]:.3f} m{'':15s}  {vals[2]:.3f} m")
    print(f" mean  {np.mean(cols[0]):.3f} m  {np.mean(cols[1]):.3f} m{'':15s}  "
          f"{np.mean(cols[2]):.3f} m")


if __name__ == "__main__":
    main()
