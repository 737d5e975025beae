# One process: a torchrl Collector over the batched env (all trials of a loop in one batch).
name: single
workers: 1
