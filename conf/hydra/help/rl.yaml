# `dbmm-rl --help` (selected in conf/rl.yaml's defaults).
app_name: dbmm-rl
header: ""
footer: ""
template: |-
  dbmm-rl: train a maintenance policy with TorchRL (PPO or DQN) acting on beliefs, and evaluate
  it in the true benchmark env with common random numbers.

  Usage: dbmm-rl [rl=ppo|dqn] [env=bridge|railway] [belief=...] [KEY=VALUE ...]

  == Keys ==
    rl=ppo                  the algorithm: ppo | dqn (rl.lr=..., rl.<key>=... its settings)
    env=bridge              the benchmark: bridge | railway
    belief=exact            the policy's input: exact (known-model belief) | dbmm (a learned model's
                            belief, needs dbmm_path) | none (the raw observation) | lstm (PPO only)
    sim="true"              train in the benchmark env, or learned: in the DBMM as a simulator
    dbmm_path=DIR           a dbmm-train or dbmm-fit run dir (belief=dbmm, sim=learned)
    gamma=0.95              discount factor
    iterations=60           collection batches of n_envs=32 full trials each
    eval_every=5            evaluate every this many iterations, on eval_trials=500 trials
    time_limit=null         seconds; stop after the next evaluation once exceeded
    seed=0                  training seed; eval_seed=12345 fixes the evaluation trials
    progress=false          no progress bar
    hydra.run.dir=DIR       run directory (default outputs/rl/<env>/<belief>/<date>_<time>/)

  == Outputs (in the run directory) ==
    metrics.csv             one row per evaluation: env steps, mean discounted return, 95 % interval
    policy.pt, policy_best.pt   the last evaluated policy and the best one (dbmm_rl.decisions.rl.load_policy)
    summary.json            best and final evaluation returns, env steps, seconds, the config
    learning_curve.png      evaluation return against env steps
    rl.log, .hydra/         the log and the composed config of the run

  Example: dbmm-rl env=bridge belief=dbmm dbmm_path=runs/fit1 rl=ppo hydra.run.dir=runs/rl1

  All keys with their values: `dbmm-rl --cfg job`. Documentation: docs/decisions.md.
