# The paper's plain networks (one hidden layer of 100 ReLU units each); for Gaussian beliefs
# also the mixture family (the moment form needs a single Gaussian).
defaults:
  - dbmm
  - _self_
architecture: mlp
