# Replay of UTIAS MRCLAM run 6 (5 robots, 15 landmarks, Vicon truth): `ddfsim replay mrclam PATH`.
# Why each value: docs/experiments.md "How mrclam.yaml is set". Every key: docs/configuration.md.
# The world section is not used by the replay (the scenario comes from the dataset).
base: default.yaml
robots:
  count: 5                    # the run's 5 robots
motion:
  dt: 0.4                     # s; = replay.dt
  odometry_sigma_xy: 0.0049   # m per 0.4 s step, per axis; measured against Vicon
  odometry_sigma_theta: 0.0160  # rad per 0.4 s step; measured against Vicon, with the turn
                                # calibration below (0.0171 rad without it)
sensing:
  sigma_range: 0.178          # m; measured against Vicon (0.1 % gross outliers left out)
  sigma_bearing: 0.0136       # rad; measured against Vicon, detections compensated
  range: 10.0                 # m; the longest detection of run 6 is 8.6 m: none dropped
  fov: null                   # not applied by the replay (the camera had its own)
  line_of_sight: false        # not applied by the replay: no obstacles are known
comms:
  range: 10.0                 # m; the room is about 11 m across: nearly always linked
  line_of_sight: false
agent:
  robust_kernel: 1.345        # sigmas; Huber threshold for the detections' gross outliers
  gate_covariance: isam2      # local association's joint covariance from ISAM2
  condense_every: 10          # steps (4 s of data)
  reassociate_every: 100      # steps between in-run re-associations, cluster by cluster
  reassociate_min_detections: 10  # count; fewer detections: dropped at re-association
  reassociate_discarded: true # re-association takes the ambiguous (discarded) detections again
  reassociate_rounds: 3       # associate, rebuild, associate again: three times at each
  split_same_step: true       # a detection whose candidates others of its step took: new landmark
  relocalize_after: 10        # steps without a committed detection before a robot is lost
  relocalize_margin: 30.0     # chi2; the accepted pose correction's lead over any other
  relocalize_min_span: 0.5    # m; matched landmarks must span this (one cluster fixes no heading)
association:
  match_conflict_radius: 0.15  # m; under the closest pair of landmarks (0.18 m)
  match_min_side: 1.0          # m; triangle sides between clusters only
  match_min_quality: 8         # count; inliers - conflicts of an accepted match
  match_cluster_radius: 0.6    # m; run 6: members <= 0.36 m apart, clusters >= 1.7 m
neighborhood:
  k: 5                        # the whole team: 5 robots
  refresh_every: 10           # steps; with the condense schedule
  outvote: 2                  # robots that must agree on a cluster to outvote other copies
  outvote_centroid: 0.0       # m; outvoted copies kept as their centroid, std added 0
  chain: true                 # maps that match a neighbour's join through it
replay:
  dt: 0.4                     # s; replay step (0.4 s for run time; cost grows with poses squared)
  robots_as: drop             # detections of other robots are dropped (counted)
  compensate: true            # detections re-expressed at their step's time
  odometry_lag: 0.17          # s; actuation lag fitted against Vicon
  turn_scale: 0.9002          # ratio; true turn / commanded, fitted against Vicon
  turn_rate_bias: -0.00200    # rad/s; drift to the right while moving, fitted against Vicon
  until: truth                # end where robot 1's Vicon truth ends (756 s)
run:
  steps: null                 # every step of the dataset (replay.until: truth; run 6: 1890)
  centralized_every: 50       # steps; the reference (scoring only) solved in batch this often
