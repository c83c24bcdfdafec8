# The embedded default: 5 robots in a 20 m square, 100 steps of 1 s.
# Every key, its unit and default: docs/configuration.md. Override any key with --set section.key=value.
world:
  size: 20.0                  # m
  obstacles: 4
  rectangle_fraction: 0.5
  obstacle_edge_mean: 2.0     # m
  obstacle_edge_std: 0.5      # m
  landmarks: 30               # free landmarks, beyond area and obstacle corners
  min_landmark_separation: 1.0  # m
robots:
  count: 5
  speed: 0.5                  # m/s
  start_distance_min: 0.5     # m
  start_distance_max: 4.0     # m
motion:
  dt: 1.0                     # s
  steering_std: 0.3           # rad/s per step
  odometry_sigma_xy: 0.05     # m
  odometry_sigma_theta: 0.01  # rad
exploration:
  radius: null                # m; null = unbounded random walk
  circle_bias: 0.0
sensing:
  range: 5.0                  # m
  fov: null                   # rad; null = all around
  sigma_range: 0.05           # m
  sigma_bearing: 0.02         # rad
  line_of_sight: true
comms:
  range: 10.0                 # m
  line_of_sight: true
  drop_probability: 0.0
  delay_steps: 0
agent:
  known_start: false
  condense_every: 1
neighborhood:
  k: 5                        # the whole 5-robot team; the bound is studied at paper scale
  refresh_every: 1
association:
  mode: unlabeled
run:
  steps: 100
  seed: 0
