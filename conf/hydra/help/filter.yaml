# `dbmm-filter --help` (selected in conf/filter.yaml's defaults).
app_name: dbmm-filter
header: ""
footer: ""
template: |-
  dbmm-filter: the beliefs of a fitted or trained DBMM on records, one row per (trial, t).

  Usage: dbmm-filter run=DIR data=PATH [out=beliefs.csv] [KEY=VALUE ...]

  == Keys ==
    run=DIR                 a dbmm-fit run dir (model.pt) or a dbmm-train run dir (checkpoint.pt),
                            or the file itself (required)
    data=PATH               CSV or Parquet records file, same spaces as the model's (required)
    out=beliefs.csv         the output table: CSV or Parquet (by suffix), written atomically
    log=null                a file to write the log to as well (e.g. log=beliefs.log)
    batch_size=512          trials per filter call
    mc_samples=64           Gaussian beliefs: draws for the predictive log-likelihood
    seed=0                  seed of those draws
    threads=1               torch intra-op threads

  == Output ==
    out                     trial, t, b_0..b_{K-1} (categorical beliefs; Gaussian: mean_i, std_i):
                            the belief after o_t (the prior where o_t is missing), and
                            predictive_loglik = log p(o_t | o_<t, a_<t) (empty where o_t is missing)
  Nothing else is written (no run directory); the log goes to the console, and to log= if set.

  Example: dbmm-filter run=runs/fit1 data=new_records.csv out=beliefs.parquet

  All keys with their values: `dbmm-filter run=DIR data=PATH --cfg job`. Documentation: docs/records.md.
