# The paper's scale: 50 robots in a 100 m square for 400 steps (Cunningham & Dellaert,
# section 5). The paper gives no densities; these keep about as many landmarks per sensor
# disc as default.yaml. Experiments below extend this file with `base: paper_50.yaml`.
base: default.yaml
world:
  size: 100.0
  obstacles: 40
  obstacle_edge_mean: 3.0
  obstacle_edge_std: 1.0
  landmarks: 700
  min_landmark_separation: 1.5
robots:
  count: 50
  start_distance_min: 2.0
  start_distance_max: 100.0
sensing:
  range: 6.0
comms:
  range: 15.0
neighborhood:
  k: 4
run:
  steps: 400
  # The world's centralized reference (scoring only) over 50 robots x 400 steps is a
  # 20,000-pose graph, solved in batch at every checkpoint from the one before (each
  # checkpoint is the optimum at its step, to gtsam's default tolerance; the eight took
  # 41.7 s, the world alone, README "Speed at paper scale"). When it
  # was ISAM2 (`python bench/bench_centralized.py` then, beside four other busy processes,
  # so the ratio is what counts): every 10 steps its updates took 613 s and the final
  # batch solve 163 s; every 50 steps, 114 s and 77 s, with the same final RMSE
  # (0.0245 m). The per-step centralized curve has a point every 50 steps.
  centralized_every: 50
# Work bounds: the agents' work per step must not grow with the team. At 50 robots, 98 %
# of the full map searches failed (robots in range whose maps do not overlap) and every new
# version of every map reached every robot; these bound both (measured: README, "Speed").
agent:
  gossip_max_maps: 4          # maps per message to a contact and step: own, then newest
  condense_lag: 10            # steps relinearized per condense; older poses folded once
association:
  search_budget: 2            # full map-matching searches per refresh: contacts first
  # A tracked match is re-verified only once a map gained a landmark or one moved 5 cm
  # (or after retry_every steps): bench/bench_cpu.py, 200 steps, A and B side by side, CPU
  # 248.4 -> 244.3 s (-1.7 %), landmark RMSEs equal to 5 digits.
  track_shift: 0.05            # m
  # The unbiased control (paper_bound_unbiased.yaml) broke robot 2 by 14.6 m for 67 steps:
  # at step 252 it matched robot 26 by chance (6 inliers, none right, runner-up 3, RMS
  # 0.089 m, mean chi2 1.68: every gate passed) while its neighbour 12 overlaps 26 for real
  # (a direct search: 13 inliers, RMS 0.022 m, at a frame 0.54 rad and 28 m from the one
  # composed through robot 2). Checking such cycles drops the weakest match.
  cycle_check: true
  # A chance alignment (7 inliers, runner-up 5: all 7 wrong) passed the margin at step 172
  # of this config and broke robot 42's neighborhood for the rest of the run; thousands of
  # searches a run need the ratio test too.
  match_runner_ratio: 2.0
  # Three more (robot 23 from step 317: 7-8 inliers, runner-up 2-3, all wrong) fitted at
  # 0.25-0.30 m RMS where every true match fitted at 0.02-0.074 m (bench/trace_matches.py).
  match_max_rms: 0.15          # m
  # The exploration-bound study (robots circling their starts, many more overlapping
  # searches) found chance alignments that pass both at the edge: 6 inliers, all wrong,
  # RMS 0.12-0.14 m, runner-up 0-3, and broke robots 10 and 40 of paper_bound_r10 (14 m,
  # 29 m). Their inliers' mean chi2 was 3.07-5.76, that of the 198 true matches of the same
  # 260 steps 0.06-2.76, median 0.50 (bench/judge_matches.py --config
  # launch_configs/paper_bound_r10.yaml --steps 260 --set association.match_max_chi2=null;
  # the gate on, they are refused and never recorded).
  match_max_chi2: 3.0
  # Every chance alignment traced at paper scale had 6 or 7 inliers, and the 20 m run's
  # (robots 30, 5, 18, 37: 5-31 m off, 147 robot-steps) passed every gate with no cycle to
  # contradict them (robot 5 at step 109: 7 inliers, none right, runner-up 3, RMS 0.143 m,
  # mean chi2 1.70; bench/snapshot_matches.py 5 109). Quality >= 7 instead of the default
  # 6, the four exploration-bound runs (ddfsim run ... --set association.match_min_quality=7,
  # against the rows of the README without it): broken robot-steps (neighborhood over 1 m)
  # 20 m 147 -> 18, unbiased 1 -> 0, 5 m and 10 m 0 -> 0; final neighborhood RMSE the same
  # (20 m 0.029, 10 m 0.027, 5 m 0.036 m) or better (unbiased 0.034 -> 0.033 m). Fusion comes
  # a little later: robots per neighborhood at step 199 5 m 2.68 -> 2.48, 10 m 3.62 -> 3.54,
  # unbiased 3.28 -> 3.08, 20 m 3.78 -> 3.78.
  match_min_quality: 7
