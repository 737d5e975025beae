# Adam as the authors ran it: betas (0.9, 0.999), element-wise gradient clipping.
# lr: the paper's 1e-4 with 1000 epochs per update does not fit the 10-minute budget; 1e-2 at
# batch 250, measured in the bridge default run (docs/EXPERIMENTS.md, docs/training.md).
name: adam
lr: 1.0e-2
betas: [0.9, 0.999]
weight_decay: 0.0
clip_value: 10.0      # element-wise gradient clipping (Pyro ClippedAdam style); null = off
lr_decay: 1.0         # multiplicative lr decay per gradient step (1.0: none)
initial_prior_lr: null  # b̃_0's own lr (a second parameter group); null: optim.lr
# Collect and evaluate with an exponential moving average of the trained weights, this decay per
# gradient step (dbmm_rl/training/averaging.py); null: with the trained weights themselves.
ema_decay: null
