# Adam as the authors ran it: betas (0.9, 0.999), element-wise gradient clipping.
# MEASURED-DEFAULTS (DBMM engineer): the paper's lr 1e-4 with 1000 epochs per update does not fit
# the 10-minute budget; REFERENCE.md's pilots used 3e-3..1e-2. Set lr from the measurements.
name: adam
lr: 3.0e-3
betas: [0.9, 0.999]
weight_decay: 0.0
clip_value: 10.0      # element-wise gradient clipping (Pyro ClippedAdam style); null = off
lr_decay: 1.0         # multiplicative lr decay per gradient step (continuous: 0.999)
