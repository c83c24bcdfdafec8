# Paper figures 4-6: exploration bounded to a 5 m radius around each start, biased to
# circle it; 50 robots, 400 steps, K = 4.
base: paper_50.yaml
exploration:
  radius: 5.0
  circle_bias: 0.3
neighborhood:
  k: 4
