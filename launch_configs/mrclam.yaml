# Replay of the UTIAS MRCLAM dataset, run 6 (5 robots, 15 landmarks, Vicon truth):
# world_server/replay.py, ReplayWorld(cfg, dataset_dir). The world section is not used by
# the replay (the scenario comes from the dataset). Every key: common/config.py.
base: default.yaml
robots:
  count: 5                    # the run's 5 robots
motion:
  dt: 0.2                     # s; = replay.dt
  # Odometry (integrated commanded velocities, replay.odometry_lag applied) against the
  # Vicon motion between the same step times, bench/measure_mrclam_noise.py: per 0.2 s step
  # the forward error std is 0.0028 m (lateral 0.0007 m; one sigma per axis, so the larger)
  # and the heading error std 0.0111 rad. The errors are correlated in time (over 5 s
  # windows the per-step equivalent is 0.006 m / 0.0125 rad), but these per-step values
  # gave the better centralized solve (bench/mrclam_centralized.py, prior at robot 1's
  # start: landmark RMSE 0.039 m against 0.055 m with the 5 s values; 0.038 m now).
  odometry_sigma_xy: 0.0028   # m per step, per axis
  odometry_sigma_theta: 0.0111  # rad per step
sensing:
  # Detections as delivered at their step (replay.compensate on, through the lagged
  # odometry) against truth from the Vicon pose at the step and the surveyed landmark,
  # bench/measure_mrclam_noise.py: bearing std 0.0127 rad (0.0144 uncompensated) and range
  # std 0.178 m once the 0.1 % gross outliers (bearing off by ~3 rad or range by ~3 m) are
  # left out; robust (1.4826 MAD) 0.0087 rad and 0.126 m. Range noise grows with range
  # (robust 0.05 m under 2 m, 0.2 m at 4-8 m). The outliers need a robust kernel.
  sigma_range: 0.178          # m
  sigma_bearing: 0.0127       # rad
  range: 10.0                 # m; the longest detection of run 6 is 8.6 m: none dropped
  fov: null                   # not applied by the replay (the camera had its own)
  line_of_sight: false        # not applied by the replay: no obstacles are known
comms:
  range: 10.0                 # m; the room is about 11 m across: nearly always linked
  line_of_sight: false
replay:
  dt: 0.2                     # s
  robots_as: drop             # detections of other robots are dropped (counted)
  compensate: true
  # Fitted against Vicon (bench/measure_mrclam_noise.py): the heading error std per step is
  # smallest at 0.17 s (0.011 rad, against 0.0205 rad without the lag).
  odometry_lag: 0.17          # s
  until: truth                # end where robot 1's Vicon truth ends (756 s)
run:
  steps: 3780                 # every step of replay.until: truth at 0.2 s
