# dbmm-decide: the next action for every asset (dbmm_rl/decisions/decide.py).
#   dbmm-decide policy=runs/solve1 data=records.csv out=actions.csv
defaults:
  - decide_schema
  - override hydra/help: decide
  - override hydra/job_logging: console
  - _self_

policy: ???            # dbmm-solve run dir (alpha vectors) or dbmm-rl run dir (its actor)
data: ???              # CSV or Parquet records: trial, t, observation, action (last row's action empty)
out: actions.csv       # CSV or Parquet (by suffix)
threads: 1

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
