# Resilience: the embedded default with 8 robots for 200 steps; robot 2's agent is killed at
# step 60 and started again at 120 (it resumes from its last completed step, with the 60
# steps of odometry it missed as one motion; --set faults.restart_from=neighbours brings it
# back with nothing instead: it starts over and takes its map back from its neighbours'
# caches), and robots 0-3 and 4-7 are partitioned for steps 140-159. Swept over comms.drop_probability in docs/experiments.md ("Faults");
# the faults.* keys: docs/configuration.md.
base: default.yaml
robots:
  count: 8
agent:
  # A robot back from 60 missed steps is lost (its odometry alone spreads over metres):
  # re-localize it against its own map, the correction's prior being its pose's marginal
  # covariance, which the composed odometry of the gap sets.
  relocalize_after: 10
  relocalize_prior: marginal
run:
  steps: 200
faults:
  kill: "2@60"
  restart: "2@120"
  partition: "0-3|4-7@140+20"
