# Paper figure 3: unbounded exploration, 50 robots, 100 steps, neighborhood size K = 4.
base: paper_50.yaml
exploration:
  radius: null
  circle_bias: 0.0
neighborhood:
  k: 4
run:
  steps: 100
