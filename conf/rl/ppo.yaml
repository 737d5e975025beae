# PPO: torchrl ClipPPOLoss + GAE, trajectory-level minibatches.
defaults:
  - ppo_schema
  - _self_
name: ppo
lr: 3.0e-3
epochs: 4
minibatches: 4
clip_epsilon: 0.2
entropy_coeff: 0.01
critic_coeff: 0.5
lmbda: 0.95
max_grad_norm: 1.0
