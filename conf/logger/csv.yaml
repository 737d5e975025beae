# torchrl.record.loggers.CSVLogger under <run dir>/logs (metrics.csv is always written too).
name: csv
