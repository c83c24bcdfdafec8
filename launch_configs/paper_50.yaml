# The paper's scale: 50 robots in a 100 m square for 400 steps (Cunningham & Dellaert,
# section 5). The paper gives no densities; these keep about as many landmarks per sensor
# disc as default.yaml. The paper_bound_* and paper_unbounded_* configs extend this file.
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
  centralized_every: 50       # steps; the reference (scoring only) solved in batch this often
# Work bounds: an agent's work per step must not grow with the team; the gates refuse the
# chance alignments of thousands of searches a run. Why each: docs/decisions.md.
agent:
  gossip_max_maps: 4          # maps per message to a contact and step: own, then newest
  condense_lag: 10            # steps relinearized per condense; older poses folded once
association:
  search_budget: 2            # full map-matching searches per refresh: contacts first
  track_shift: 0.05           # m; a tracked match is re-verified once a map moved this far
  cycle_check: true           # neighbours whose composed frame fails are searched directly
  match_runner_ratio: 2.0     # a match's quality must be 2 x the best different hypothesis'
  match_max_rms: 0.15         # m; inliers' RMS after the rigid fit
  match_max_chi2: 3.0         # chi2 per inlier; mean under the maps' covariances
  match_min_quality: 7        # count; inliers - conflicts (default 6)
