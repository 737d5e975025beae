# `dbmm-decide --help` (selected in conf/decide.yaml's defaults).
app_name: dbmm-decide
header: ""
footer: ""
template: |-
  dbmm-decide: the recommended next action for every asset of a records file, from a solved or
  trained policy.

  Usage: dbmm-decide policy=DIR data=PATH [out=actions.csv] [KEY=VALUE ...]

  == Keys ==
    policy=DIR              a dbmm-solve run dir (alpha vectors) or a dbmm-rl run dir (its actor)
                            (required)
    data=PATH               CSV or Parquet records: trial, t, observation, action (a trial's last
                            row may leave its action empty) (required)
    out=actions.csv         the output table: CSV or Parquet (by suffix), written atomically
    threads=1               torch intra-op threads

  == Output ==
    out                     one row per (trial, t): trial, t, action (recommended after that row's
                            observation; a trial's last row is its current decision), value
                            (expected discounted reward-to-go), the belief b_0..b_{K-1} and, for
                            an ensemble, agree

  Example: dbmm-decide policy=runs/solve1 data=records.csv out=actions.csv

  All keys with their values: `dbmm-decide policy=DIR data=PATH --cfg job`. Documentation: docs/decisions.md.
