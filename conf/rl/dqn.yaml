# DQN: torchrl DQNLoss (double DQN), replay buffer, ε-greedy, soft target updates.
defaults:
  - dqn_schema
  - _self_
name: dqn
lr: 1.0e-3
buffer_size: 100000
batch_size: 256
updates_per_iteration: 100
tau: 0.02
eps_init: 1.0
eps_end: 0.05
eps_fraction: 0.5
double_dqn: true
max_grad_norm: 10.0
