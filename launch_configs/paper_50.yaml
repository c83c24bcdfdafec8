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
