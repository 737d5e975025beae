# Algorithm 1: `evaluations` loops of (collect `trials` trials with the current DBMM filtering
# online → evaluate on them → add to buffer → update).
evaluations: 20
trials: 500
# Gradient steps per loop. The authors ran 1000 epochs per update (≈ 10^4 steps at batch 50),
# far outside the 10-minute budget of the default bridge run: a fixed step budget instead.
# 100 steps × 20 loops at batch 250 (bayes nets: 67 ms CPU per step) ≈ 2.5 min of updates.
# MEASURED-DEFAULTS (DBMM engineer): updates and batch_size from the bridge measurements.
updates: 100
epochs: null          # if set, overrides `updates` with epochs × ceil(buffer size / batch_size)
batch_size: 250       # sequences per minibatch (the authors: 50)
# null: whole trials. An int: windows of that many steps starting at a random step, filtered
# from the belief the online filter stored there (non-autoregressive models only).
slice_len: null
buffer: all           # all: every trial so far (discrete) | latest: the newest loop only
storage: memory       # memory | memmap (on-disk buffer under <run dir>/buffer)
# The learned-simulator check (gen_tv / gen_w1): trials generated from the DBMM per loop.
simulator_trials: ${loop.trials}
progress: true        # tqdm bars
figures: true         # PNG figures, redrawn after every loop
