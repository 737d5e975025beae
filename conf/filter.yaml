# dbmm-filter: beliefs of a fitted DBMM on records (dbmm_rl/records/filter_app.py).
#   dbmm-filter run=runs/fit1 data=new_records.csv out=beliefs.csv
defaults:
  - filter_schema
  - _self_

run: ???               # dbmm-fit run dir / model.pt, or dbmm-train run dir / checkpoint.pt
data: ???              # CSV or Parquet records file
out: beliefs.csv       # CSV or Parquet (by suffix)
batch_size: 512        # trials per filter call (larger batches fall out of cache: slower)
mc_samples: 64         # Gaussian beliefs: draws for the predictive log-likelihood
seed: 0
threads: 1
smooth: false          # also smoothed_k = p(s_t | whole trial) and viterbi (most likely state path)

hydra:
  run:
    dir: outputs/filter/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
  job:
    chdir: false
