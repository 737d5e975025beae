# Algorithm 1: `evaluations` loops of (collect `trials` trials with the current DBMM filtering
# online → evaluate on them → add to buffer → update).
evaluations: 20
trials: 500
# Gradient steps per loop. The authors ran 1000 epochs per update (≈ 10^4 steps at batch 50),
# far outside the 10-minute budget of the default bridge run: a fixed step budget instead.
# 100 steps × 20 loops at batch 250 (bayes nets: 67 ms CPU per step) ≈ 2.5 min of updates.
updates: 100
epochs: null          # if set, overrides `updates` with epochs × ceil(buffer size / batch_size)
# Sequences per minibatch (the authors: 50): 250, or every trial of a smaller run. A number set
# on the command line must be <= loop.trials.
batch_size: ${min:250,${loop.trials}}
# null: whole trials. An int: windows of that many steps starting at a random step, filtered
# from the belief the online filter stored there (non-autoregressive models only).
slice_len: null
buffer: all           # all: every trial so far (discrete) | latest: the newest loop only
storage: memory       # memory | memmap (on-disk buffer under <run dir>/buffer)
# The learned-simulator check (gen_tv / gen_w1): trials generated from the DBMM per loop.
simulator_trials: ${loop.trials}
progress: true        # tqdm bars
figures: true         # PNG figures, redrawn after every loop
# Global search of the likelihood basin (dbmm_rl/training/global_init.py): at the start of the update of
# the loops listed, a population of IO-HMMs (plus the DBMM's own) runs batched Baum–Welch on the
# replay buffer; the restart with the best held-out log-likelihood replaces the DBMM's matrices
# if it beats the DBMM's held-out ELBO by `significance` standard errors. [] = off. Needs a
# Bayes-structured DBMM with a non-autoregressive categorical κ.
# Why and measurements: docs/EXPERIMENTS.md, "Global search of the likelihood basin".
init_search:
  loops: []
  restarts: 16          # first population: starts around an ordered deterioration model
  keep: 4               # population size after every search (the best by held-out log-lik)
  iterations: 25        # EM iterations per search (the population carries over between searches)
  max_trials: 1500      # EM runs on at most this many buffer trials (a seeded subsample)
  holdout: 0.2          # every round(1/holdout)-th buffer trial (and every one EM does not fit) selects the winner
  concentration: 5.0    # Dirichlet weight of the ordered base model in every start
  noise: 0.5            # Dirichlet pseudo-count on every entry of a start
  significance: 2.0     # paired held-out gain, in standard errors, needed to replace the DBMM
  # Yardstick of that gain: dbmm_elbo (the DBMM's held-out ELBO, trained on those trials) |
  # own_fit (either that or, for another basin, the DBMM's own IO-HMM after the same EM).
  reference: own_fit
  # Split-merge moves of the DBMM's own IO-HMM join the starts in these loops (a subset of `loops`).
  split_merge_loops: []
  split_merge_top: 4        # candidates kept after the screening, fitted with the population
  split_merge_screen: 10    # EM iterations of the screening (all candidates, one batched call)
  split_merge_trials: 1500  # screening trials (the first of the seeded fitting subsample)
  split_merge_perturb: 0.5  # log-scale noise that pulls the two halves of a split apart
  split_merge_draws: 3      # independent perturbations per move (EM escapes along some faster)
  # After the gradient steps of every loop from this one on, the DBMM's own IO-HMM fitted over the
  # whole buffer (polish_iterations EM iterations) replaces the DBMM's matrices (not limited to
  # `loops`). null = off.
  polish_from: null
  polish_iterations: 25
  # From this loop on (>= polish_from) the polish is L-BFGS in EM's metric (global_init.lbfgs_fit)
  # with polish_lbfgs_passes forward-backward passes instead of EM: the same objective, followed
  # many times faster along the likelihood's flat ridges. null = EM in every polish loop.
  polish_lbfgs_from: null
  polish_lbfgs_passes: 20
# A population of DBMM restarts (dbmm_rl/training/population.py): `size` DBMMs from different
# initialisation seeds train side by side on the same minibatches; while more than one is alive,
# every loop scores them by the ELBO on the trials just collected (not yet trained on) and the
# best becomes the DBMM that collects and is evaluated; at the loops in `select_at` only the best
# `keep[i]` survive. size 1 = off. Cannot be combined with init_search.
population:
  size: 1
  select_at: []
  keep: []
