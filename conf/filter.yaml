# dbmm-filter: beliefs of a fitted DBMM on records (dbmm_rl/records/filter_app.py).
#   dbmm-filter run=runs/fit1 data=new_records.csv out=beliefs.csv
defaults:
  - filter_schema
  - override hydra/help: filter
  # the log on the console only (log=FILE adds a file): a filter run writes nothing but out=
  - override hydra/job_logging: console
  - _self_

run: ???               # dbmm-fit run dir / model.pt, or dbmm-train run dir / checkpoint.pt
data: ???              # CSV or Parquet records file
out: beliefs.csv       # CSV or Parquet (by suffix)
log: null              # a file to write the log to as well (e.g. beliefs.log beside out)
batch_size: 512        # trials per filter call (larger batches fall out of cache: slower)
mc_samples: 64         # Gaussian beliefs: draws for the predictive log-likelihood
seed: 0
threads: 1

hydra:
  run:
    dir: .             # no run directory: nothing is written but out= (and log= when set)
  output_subdir: null
  job:
    chdir: false
