# Paper figures 4-6, control case: unbiased random walk, 50 robots, 400 steps, K = 4.
base: paper_50.yaml
exploration:
  radius: null
  circle_bias: 0.0
neighborhood:
  k: 4
