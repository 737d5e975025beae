# dbmm-rl: train a maintenance policy with TorchRL (PPO or DQN) on beliefs; evaluate in the true env.
defaults:
  - rl_schema
  - rl: ppo
  - model: bayes     # unused here; present because an env file may override it (railway)
  - env: bridge
  - override hydra/help: rl
  - _self_

belief: exact        # exact | dbmm | none | lstm
sim: "true"          # "true": the benchmark env; learned: the DBMM as a simulator (needs dbmm_path)
dbmm_path: null      # dbmm-train / dbmm-fit run dir (belief=dbmm, sim=learned)
gamma: 0.95
seed: 0
n_envs: 32           # trials per collected batch (each batch = n_envs full trials)
iterations: 60
eval_every: 5
eval_trials: 500     # fresh trials per evaluation, same env seed every time (common random numbers)
eval_seed: 12345
hidden: 64
reward_scale: 0.01   # rewards are scaled for the losses only; evaluation reports raw returns
time_limit: null     # seconds; stop (after an evaluation) once exceeded
progress: true
threads: 1
learned:
  reward_table: null # [A][K] reward per learned state; null: align to the true states (docs/decisions.md)
  align_trials: 500

hydra:
  run:
    dir: outputs/rl/${env.name}/${belief}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
