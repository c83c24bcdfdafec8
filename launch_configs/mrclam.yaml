# Replay of the UTIAS MRCLAM dataset, run 6 (5 robots, 15 landmarks, Vicon truth):
# `ddfsim replay mrclam DATASET_DIR` (world_server/replay.py, ReplayWorld(cfg, dataset_dir)).
# The world section is not used by the replay (the scenario comes from the dataset). Every
# key: common/config.py.
#
# Step and schedules, chosen for run time at unchanged accuracy (full replay of run 6 with
# known association, `ddfsim replay mrclam DIR --set association.mode=known`, measured here
# with each run on one core of this 2-core machine; Rerun drawing every 5th step unless
# said otherwise):
#   replay.dt 0.2 s, condense / refresh every 10 steps (2 s): CPU 395 s (drawing every 10th
#     step; 485 s drawing every step), neighborhood RMSE 0.031 m, centralized 0.037 m;
#   replay.dt 0.2 s, condense / refresh every 25 steps (5 s): CPU 313 s, the same RMSEs,
#     online trajectory error 0.300 m;
#   replay.dt 0.4 s, condense / refresh every 10 steps (4 s):  CPU 144 s (160 s drawing every
#     2nd step, the command's default), neighborhood RMSE 0.033 m, centralized 0.037 m,
#     online trajectory error 0.304 m;
#   replay.dt 0.5 s, condense / refresh every 2 steps (1 s), drawing every step: CPU 254 s,
#     neighborhood RMSE 0.037 m, centralized 0.040 m.
# The run's cost grows with the square of the pose count (every local update, condense and
# the centralized reference touch every pose so far), so the step is the strong lever; 0.4 s
# keeps the centralized optimum (bench/mrclam_centralized.py: 0.0376 m at 0.2 s, 0.0400 m
# at 0.4 s, 0.0416 m at 0.5 s, from dead reckoning) and the agents' accuracy within 6 %.
base: default.yaml
robots:
  count: 5                    # the run's 5 robots
motion:
  dt: 0.4                     # s; = replay.dt
  # Odometry (integrated commanded velocities, replay.odometry_lag applied) against the
  # Vicon motion between the same step times, bench/measure_mrclam_noise.py --dt 0.4
  # --lag 0.17: per 0.4 s step the forward error std is 0.0049 m (lateral 0.0011 m; one
  # sigma per axis, so the larger) and the heading error std 0.0171 rad. (At --dt 0.2:
  # 0.0028 m / 0.0111 rad per 0.2 s step, the same per second.) The errors are correlated
  # in time (over 2 s windows the per-step equivalent is 0.0078 m / 0.0166 rad), but the
  # per-step values gave the better centralized solve (bench/mrclam_centralized.py, prior
  # at robot 1's start: landmark RMSE 0.039 m against 0.055 m with the 5 s values, at
  # 0.2 s steps).
  # With the turn calibration (replay.turn_scale / turn_rate_bias below, same command with
  # --turn-scale 0.9002 --turn-bias -0.0020) the heading error std is 0.0160 rad (0.0171
  # without it); its mean -0.0000 rad (+0.0012 without: a drift of 0.5 rad in 400 steps).
  odometry_sigma_xy: 0.0049   # m per step, per axis
  odometry_sigma_theta: 0.0160  # rad per step
sensing:
  # Detections as delivered at their step (replay.compensate on, through the lagged
  # odometry) against truth from the Vicon pose at the step and the surveyed landmark,
  # bench/measure_mrclam_noise.py --dt 0.4: bearing std 0.0136 rad (0.0183 uncompensated;
  # 0.0127 at 0.2 s steps) and range std 0.178 m once the 0.1 % gross outliers (bearing off
  # by ~3 rad or range by ~3 m) are left out; robust (1.4826 MAD) 0.0091 rad and 0.127 m.
  # Range noise grows with range (robust 0.05 m under 2 m, 0.2 m at 4-8 m; ranges are
  # quantized, in steps of about 0.18 m at 7 m). The outliers need a robust kernel
  # (agent.robust_kernel).
  sigma_range: 0.178          # m
  sigma_bearing: 0.0136       # rad
  range: 10.0                 # m; the longest detection of run 6 is 8.6 m: none dropped
  fov: null                   # not applied by the replay (the camera had its own)
  line_of_sight: false        # not applied by the replay: no obstacles are known
comms:
  range: 10.0                 # m; the room is about 11 m across: nearly always linked
  line_of_sight: false
agent:
  # Huber threshold (in sigmas) on the bearing-range factors: the usual 95 %-efficiency
  # value; it bounds the pull of the gross outliers above. The centralized reference uses
  # the same kernel (world_server/scoring.py), so the comparison stays fair.
  robust_kernel: 1.345
  # Local association gates with ISAM2's joint marginal here. With the condensed map's pose
  # joint (the default since 7efd93c; here fresh one step in ten, condense_every: 10) the
  # unlabeled replay's neighborhood RMSE was 0.072 m against 0.060 m (2.15 x the
  # centralized 0.033 m instead of 1.79 x), its local maps unchanged (0.140 m). One run of
  # one dataset: whether that is the covariance or one match gone another way early in the
  # run was not measured.
  gate_covariance: isam2
  # Condense every 10 steps (4 s of data): each condense linearizes the whole local graph,
  # so its cost grows with the run; the maps change little in 4 s (the robots drive at
  # about 0.1-0.2 m/s) and the last condense is at most 9 steps before the end.
  condense_every: 10
  # Unlabeled association (issue 6). Run 6's 15 landmarks stand in 6 tight clusters
  # (members 0.18-0.36 m apart, clusters 1.7-3 m apart; members closer than the range
  # noise), and the robots go up to 78 s without a detection, after which odometry alone
  # is off by up to 0.5 rad / 0.8 m.
  # bench/mrclam_local_association.py (local maps only, no comms, rigid fit to truth),
  # mean over the 5 robots of the local-map RMSE: plain nearest neighbour 0.864 m; with
  #   split_same_step: true alone 1.40 m;
  #   + relocalize_after: 10, relocalize_margin: 10: 1.09 m;
  #   + relocalize_after: 10, relocalize_margin: 30: 0.392 m (0.18-0.32 m for 4 robots);
  #   + relocalize_after: 5, relocalize_margin: 30: 1.15 m (robot 3 at 4.2 m).
  # The full replay (landmark RMSE local / neighborhood; centralized 0.035 m):
  #   plain nearest neighbour, default map matching: 0.918 / 0.918 m;
  #   the 0.392 m setting, default map matching: 1.518 / 1.666 m (robot 4 accepted one
  #     chance alignment with another robot, correspondence precision 0: 5.9 m);
  #   the 0.392 m setting with the association section's matching keys (enabled here):
  #     0.716 / 0.597 m, correspondences P / R 0.553 / 0.182, local association P / R
  #     0.608 / 0.248, wall 158 s; at the end robots 0 and 3 at 0.23 m, 1, 2 and 4 at
  #     0.80-0.88 m (robot 2's own map is 0.95 m off, and it is in their neighborhoods).
  # With the turn calibration (replay.turn_scale, turn_rate_bias; every number above is
  # without it): bench mean local RMSE 0.284 m (robots 0.573 / 0.193 / 0.163 / 0.170 /
  # 0.321 m: robot 2's bent map is gone, robot 0 now takes a 2.2 m re-localization from 3
  # landmarks with no competing hypothesis at step 1430); the full replay local 0.737 m,
  # neighborhood 0.322 m (robots 0.18-0.49 m), centralized 0.033 m, correspondences P / R
  # 0.561 / 0.188, local association P / R 0.638 / 0.331. (The unclipped least-squares
  # fit, 0.889 and -0.00168 rad/s on every step, gave neighborhood 0.235 m, and 0.9002 with
  # the bias on standing steps too 0.418 m: the unlabeled result swings with one robot's
  # re-localizations, so compare settings over the whole table, not one run's mean.)
  # Inside the clusters nearest neighbour still mixes the members (pair precision 0.6
  # where every cluster is right), which alone keeps the maps at 0.2-0.3 m. Tried against
  # that, in the bench (mean local RMSE, 0.392 m with the settings here), and not enabled:
  #   range_sigma_per_m: 0.03 (range std 0.03 m per m, in gating and factors): 0.663 m,
  #     0.045: 0.556 m (robots 0, 1 a little better, 2 and 4 worse; pair precision the same);
  #   association_max_range: 3.0: 2.44 m, 4.5: 2.35 m (the robots are lost far more often).
  # Re-localizations matched on one cluster (issue 6, branch issue6-s5): judged against
  # Vicon, every correction accepted on run 6 whose matched landmarks spanned under 0.5 m
  # (one cluster: inliers closer than relocalize.py's pair_min, so a translation-only fit,
  # mostly with no competing hypothesis) left the pose worse: robot 0 at step 1430 1.11 ->
  # 2.54 m (its 0.59 rad heading error untouched), robot 1 k1504 0.89 -> 1.63 m, robot 4
  # k829 1.30 -> 3.10 m and k1107 0.47 -> 3.00 m. relocalize_min_span 0.5 m (= pair_min, the
  # shortest pair that fixes a rotation) refuses them: bench mean local RMSE 0.272 m
  # (robots 0.582 / 0.186 / 0.163 / 0.170 / 0.261; 0.284 m without), full replay local
  # 0.436 m, neighborhood 0.298 m (median 0.231, worst robot 0 at 0.521 m), centralized
  # 0.033 m, local association P / R 0.644 / 0.319. With 1.0 m (match_min_side's reason):
  # bench 0.293 m, full replay local 0.604 m, neighborhood 0.330 m (worse than without):
  # the gain is inside the run's chaos, the rule's case is the Vicon judgement. Robot 0
  # stays at 0.58 m: at step 1437 it takes a 1.6 m correction from 4 landmarks over two
  # clusters (runner-up 90.7), its heading still 0.47 rad off.
  # Other rules tried in the bench and not kept (mean local RMSE): 4 landmarks when there is
  # no competing hypothesis 0.272 m (the same refusals here), 5: 0.330 m; a 'nothing
  # matches' runner-up (m x outlier) 0.284 m (never binding); unopposed corrections capped at
  # prior chi2 3.53: 0.393 m.
  # joint_compatibility (JCBB over a step's detections; 83 % of the detections and of the
  # within-cluster swaps are in steps with two or more): pair precision 0.65 / 0.65 / 0.65 /
  # 0.76 / 0.59 -> 0.69 / 0.73 / 0.87 / 0.81 / 0.75, bench 0.294 m (robot 2 at 0.31 m keeps
  # duplicate copies of half its map); full replay local 0.400 m, neighborhood 0.417 m,
  # local association P / R 0.782 / 0.419, correspondences 0.625 / 0.219. With
  # relocalize_min_span 0.5 / 1.0: bench 0.414 / 0.341 m. Not enabled. Discarding a
  # detection whose runner-up landmark is within 2 or 4 chi2 (precision 0.68-0.89): far more
  # detections discarded, the robots lost far more often, bench 0.46 m (0.31-0.40 m when an
  # ambiguous detection still counts as seen).
  # Max-mixture detection factors (branch issue6-mixture: each detection may pull on any
  # cluster-mate inside the 9.21 gate, whichever fits best at each relinearization): bench
  # 0.275 m leaving out the step's other landmarks, 0.333 m not; the back end's final
  # association precision barely moves (robot 0 0.646 -> 0.658): blended members are a
  # self-consistent optimum. Full replay: local 0.372 m, neighborhood 0.369 m. Not merged.
  # bench/mrclam_member_ceiling.py (README; a diagnostic, not a bound): a Gaussian mixture
  # over each true cluster's detections projected from the Vicon poses reaches 0.208 m when
  # BIC counts the members (17-21 for 15), 0.095 m with k = the most detections of the
  # cluster in one step (= the true count on every robot, no truth needed); the barcodes
  # 0.056 m. From the agents' smoothed trajectories (--poses smoothed) the barcodes give
  # 0.161 m and that rule 0.177 m: the trajectories are the limit of a one-shot fix.
  # Re-associating that way during the run and rebuilding the local graph
  # (reassociate_every, robot_agent/reassociate.py; bench/mrclam_reassociate.py, local maps
  # only): every 100 steps mean local RMSE 0.272 -> 0.205 m (robots 1, 2, 4 at 0.085-0.110
  # m; robot 0 0.55 m, its trajectory bent by a wrong re-localization), every 50: 0.210 m,
  # every 20: 0.215 m. Full replay (commit e5653ba): local 0.272 -> 0.205 m, neighborhood
  # 0.298 -> 0.207 m, local association precision 0.644 -> 0.778. Tried against robot 0's
  # bend in that bench (robots 0 and 3, local RMSE with re-association): relocalize_min_
  # landmarks 4: 0.738 / 0.155 m, relocalize_margin 60: 0.731 / 0.180 m (0.548 / 0.180 m
  # here): not kept.
  # A wrong re-localization leaves displaced copies of the clusters it was made on (robot
  # 0: ids seen 1 and 5 times, 1.2-1.5 m off); at re-association a member with fewer than
  # reassociate_min_detections detections is dropped unless first seen within the last
  # 100 steps (its detections are discarded for good; a landmark seen again later starts
  # over as a new one). Bench mean local RMSE (grace then from the newest detection, before
  # 75e4cb9) 0.205 m (1, keep all) -> 0.197 (5) / 0.153 (8) / 0.153 (10) / 0.152 (12):
  # robot 0 0.55 -> 0.27 m. Full replay with 10 (commit 434df0c):
  # local 0.205 -> 0.153 m, neighborhood 0.174 -> 0.146 m; after the review fixes of
  # 75e4cb9 (neighborhood re-solved right after a rebuild, a tracked match with too few
  # cluster pairs searched again): local 0.140 m, neighborhood 0.140 m (every robot fused
  # with 2-3 others; robot 0, still 0.26 m off, pulls the others' neighborhoods to 0.135
  # m). Every 50 steps: bench 0.138 m, full replay local 0.160 m, neighborhood 0.179 m
  # (correspondences 0.934 / 0.730): not kept. Tried and not kept: the odometry into a
  # re-localized pose with the correction's size as its std (the gap's drift released):
  # bench 0.434 m, every robot's map falls apart but robot 2's.
  reassociate_every: 100
  reassociate_min_detections: 10
  split_same_step: true
  relocalize_after: 10
  relocalize_margin: 30.0
  relocalize_min_span: 0.5    # m
association:
  # Map matching for run 6's clustered landmarks (unlabeled association only; known mode
  # matches by truth id). bench/mrclam_match_maps.py --every 50 (local maps with the
  # relocalization settings above, every pair of robots every 50 steps, 380 searches,
  # judged against truth): the defaults (conflict radius 1 m, triangle sides >= 0.5 m,
  # quality >= 6) accept 6 matches, 3 of them chance alignments 8-10 m off (every
  # cluster-mate within 1 m counts as a conflict, so the true overlap scores below its
  # chance alignments). Conflict radius 0.15 m (under the 0.18 m closest pair of
  # landmarks), sides >= 1 m (only sides between clusters: a side inside a cluster is
  # shorter than the range noise) and quality >= 8: 105 matches, none off by more than
  # 3 m, 9 of the 10 robot pairs matched; matched pairs: 806 same landmark, 557 the same
  # cluster's other member, 51 another cluster (those with robot 2's map, 0.95 m off).
  # Quality >= 6 there: 125 matches, 7 of them chance alignments (6-8 inliers); in the
  # full replay quality >= 6 ended at neighborhood 0.590 m against 0.597 m with 8 (the
  # chance alignments were not accepted there), 8 kept for the bench's margin.
  # They need the relocalization settings: with plain nearest neighbour (split_same_step
  # false, relocalize_after null) and these keys the full replay ends at local 2.495 m,
  # neighborhood 2.405 m (correspondences P / R 0.407 / 0.077), worse than the 0.918 m of
  # the default matching there: those local maps are too wrong to match safely.
  # Member pairs chosen cluster by cluster once a match is accepted (match_cluster_radius,
  # robot_agent/cluster_pairs.py): on the re-associated maps of the full replay 24 of the
  # 69 gated pairs of the final matches were wrong (another member of the same cluster:
  # each map is ~0.1 m off, as a smooth distortion that moves a cluster together, while
  # inside a cluster the members' relative positions are within 0.01-0.07 m); paired with
  # a free offset per cluster, 39 pairs, none wrong. Full replay (commit 832bfeb):
  # neighborhood 0.207 -> 0.174 m, correspondences P / R 0.611 / 0.320 -> 1.000 / 0.510.
  match_conflict_radius: 0.15  # m
  match_min_side: 1.0          # m
  match_min_quality: 8
  match_cluster_radius: 0.6    # m; run 6: members <= 0.36 m apart, clusters >= 1.8 m
neighborhood:
  k: 5                        # the whole team: 5 robots
  # Re-solve with the condense schedule: a refresh between two condenses would only see
  # the same maps again (or another robot's newer one, arriving at most 10 steps later).
  refresh_every: 10
  # Outvoting (robot_agent/neighborhood.py outvoted): with the member pairs above, the
  # maps that agree on a cluster merge it, and a map whose version of it (over-split or
  # blended members) paired with none of them used to stay in as copies, each off by its
  # own map's error (robot 4's [12, 12, 10, 10] for [10, 11, 12]). Those copies are now
  # left out of that cluster and the neighborhood solved again. Full replay (first-labelled
  # scoring, before ec88a90): neighborhood 0.140 -> 0.091 m (a50fafe), 0.087 m with the
  # over-split extras, 0.076 m with chaining below and the coalition rule (326b179).
  # Offline on the final maps the cluster radius (0.3-1.2 m) changes nothing.
  outvote: 2
  # The outvoted copies of a cluster kept as their centroid, tied to the mean of the
  # cluster's agreed landmarks (robot_agent/neighborhood.py resolve_outvoted): run 6's
  # cluster [0, 1, 2] (truth ids) is agreed on by robots 1 and 2 only, both 0.1 m off the
  # same way in their own local maps (with known association as well), while robots 0
  # and 4's outvoted versions lie on the other side; their centroids pull it back. Full
  # replay: neighborhood 0.069 m (copies dropped) -> 0.060 m with 0.0 (robots 0.070 /
  # 0.072 / 0.048 / 0.052 / 0.056 m, NEES 1.35), 0.065 m with 0.02 m; offline on the
  # final maps 0.068 m with 0.05 and 0.069 m with 0.1. 0.0: the copies' centroid has its
  # own map's covariance already; widening it for copies that are not the same members
  # as the agreed ones only lost here. The price, on noise-free maps: a map that saw one
  # of two landmarks 0.2 m apart pulls them 1.5 cm at 0.0 (0.3 cm at 0.05 m).
  outvote_centroid: 0.0       # m
  # Chaining (robot_agent/agent.py _chain): robot 0's bent map matched robots 1 and 3 only;
  # through them it reaches 2 and 4 too: robot 0's neighborhood 0.143 -> 0.064 m.
  chain: true
replay:
  dt: 0.4                     # s; see the top of this file
  robots_as: drop             # detections of other robots are dropped (counted)
  compensate: true
  # Fitted against Vicon (bench/measure_mrclam_noise.py): the heading error std per 0.2 s
  # step is smallest at 0.17 s (0.011 rad, against 0.0205 rad without the lag); the fit at
  # 0.4 s steps gives 0.20 s with almost the same std (0.0165 against 0.0171 rad), so the
  # finer fit is kept.
  odometry_lag: 0.17          # s
  # The robots turn about 10 % less than commanded and drift slowly to the right:
  # bench/measure_mrclam_noise.py --dt 0.4 --lag 0.17 fits, over every robot's steps that
  # moved (Vicon glitches over 0.1 rad left out), true heading change = 0.9002 x the
  # odometry's - 0.00200 rad/s x dt (the bias only while moving). Uncorrected, the heading
  # error averaged +0.0004 to +0.0024 rad per step per robot (the most for the dataset's
  # Robot3, index 2 here: its unlabeled map was bent by 1.2-1.8 m). A calibration of the
  # odometry as the lag and the noise sigmas are, from the same Vicon comparison.
  turn_scale: 0.9002
  turn_rate_bias: -0.00200    # rad/s
  until: truth                # end where robot 1's Vicon truth ends (756 s)
run:
  steps: 1890                 # every step of replay.until: truth at 0.4 s
