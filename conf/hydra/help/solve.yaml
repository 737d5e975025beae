# `dbmm-solve --help` (selected in conf/solve.yaml's defaults).
app_name: dbmm-solve
header: ""
footer: ""
template: |-
  dbmm-solve: bound the optimal discounted value of a known benchmark POMDP (PBVI lower bound and
  policy, FIB/sawtooth upper bound) and save the PBVI policy.

  Usage: dbmm-solve [env=bridge] [KEY=VALUE ...]

  == Keys ==
    env=bridge              the benchmark (finite observations: bridge)
    gamma=0.95              discount factor
    seed=0
    pbvi.max_beliefs=300    reachable beliefs kept (L1-separated by pbvi.min_distance=0.001)
    pbvi.expansions=30      belief-set expansions; pbvi.backups=400 value backups, pbvi.tol=1e-6
    pbvi.upper_sweeps=200   sweeps of the upper bound
    hydra.run.dir=DIR       run directory (default outputs/solve/<env>/<date>_<time>/)

  == Outputs ==
    stdout                  one JSON line: lower, upper, gamma, belief, relative_gap
    solution.json           the bounds at the env's initial belief (averaged over o_0), timings
    policy.pt               the alpha vectors (dbmm_rl.decisions.solver.load_solution)
    solve.log, .hydra/      the log and the composed config of the run

  Example: dbmm-solve env=bridge gamma=0.95 hydra.run.dir=runs/solve1

  All keys with their values: `dbmm-solve --cfg job`. Documentation: docs/decisions.md.
