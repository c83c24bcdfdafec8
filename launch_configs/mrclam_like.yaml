# A simulated MRCLAM: 5 robots in an 11 m room with 15 landmarks in tight clusters, the
# camera, noise and odometry drift measured on run 6, and mrclam.yaml's agents. Its seeds
# are where the unlabeled pipeline is tuned and checked (run 6 is scored, never tuned on):
#   ddfsim sweep launch_configs/mrclam_like.yaml --seeds 20 --out runs/mrclam_like
# Every value below is a property of the robots or the room measured on run 6 (the command
# that measures it: docs/experiments.md, "A simulated MRCLAM"), not a score.
base: mrclam.yaml
world:
  size: 11.0                  # m; the room
  obstacles: 0                # the room has none the dataset describes
  corner_landmarks: false     # the room's corners carry no barcodes
  landmarks: 15               # run 6's
  landmark_clusters: 6        # run 6: 6 clusters of 2-3
  cluster_spacing_min: 0.18   # m; run 6's closest pair
  cluster_spacing_max: 0.36   # m; run 6's farthest members of a cluster
  cluster_separation: 1.7     # m; run 6's closest clusters
robots:
  count: 5
  speed: 0.06                 # m/s; run 6's mean commanded speed, 0.042-0.064 per robot
  start_distance_min: 0.5     # m
  start_distance_max: 4.0     # m
motion:
  dt: 0.4                     # s; mrclam.yaml's step
  odometry_turn_bias: 0.001   # rad per step; run 6's drift left after the turn calibration: 0.0004-0.0024
exploration:
  radius: 3.0                 # m; the robots wander the room
  circle_bias: 0.0
sensing:
  range: 10.0                 # m; run 6's longest detection is 8.6 m
  fov: 1.15                   # rad; run 6's detections lie within +-0.57 rad of the heading
  line_of_sight: false        # point landmarks on poles: nothing in the room occludes
  frames: 2                   # camera frames per 0.4 s step
  # Run 6's detection model (ddfsim calibrate mrclam PATH --dt 0.4): a landmark in view is
  # detectable in a step with 0.486 / (1 + exp((r - 6.37 m) / 0.60 m)), and then each
  # frame reports it with 0.447 (29 % of the landmarks reported in a step are reported twice).
  frame_detection: 0.447
  detection_probability: 0.486
  detection_range_50: 6.37    # m
  detection_range_width: 0.60 # m
comms:
  range: 10.0                 # m; the room: nearly always linked
  line_of_sight: false
run:
  steps: 750                  # 300 s at 0.4 s (run 6: 756 s)
  centralized_every: 50       # steps
