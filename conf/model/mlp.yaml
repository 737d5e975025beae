# The paper's plain networks (one hidden layer of 100 ReLU units each); the continuous default,
# since the gated and Bayes-structured transitions need categorical beliefs / discrete actions.
defaults:
  - dbmm
  - _self_
architecture: mlp
