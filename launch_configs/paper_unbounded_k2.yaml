# Paper figure 3: unbounded exploration, 50 robots, 100 steps, neighborhood size K = 2.
base: paper_50.yaml
exploration:
  radius: null
  circle_bias: 0.0
neighborhood:
  k: 2
run:
  steps: 100
