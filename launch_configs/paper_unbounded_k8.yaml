# Paper figure 3: unbounded exploration, 50 robots, 100 steps, neighborhood size K = 8.
base: paper_50.yaml
exploration:
  radius: null
  circle_bias: 0.0
neighborhood:
  k: 8
run:
  steps: 100
