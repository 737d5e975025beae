# torchrl TensorboardLogger under <run dir>/logs (needs the `tensorboard` extra).
name: tensorboard
