# DBMMLoss (dbmm_rl/model/loss.py): the variational lower bound of the paper (eq. vlb_bdmm).
name: elbo
# enumerate: exact expectation over categorical states + analytic KL (no score function);
# mc: the paper's single-sample Monte Carlo estimator. Gaussian beliefs always use mc (reparam.).
estimator: enumerate
# filtering: KL to T_ω(b_{t-1}, a_{t-1}) (docs/training.md: the bound then approaches the marginal likelihood);
# open_loop: the paper's prior chain b̃_ω propagated without observations.
prior: filtering
# KL annealing: kl_weight rises linearly from kl_anneal_start to 1 over the first
# kl_anneal_steps gradient steps (the authors: 0 → 1 over the first update).
kl_anneal_start: 0.0
kl_anneal_steps: ${loop.updates}
# Monte-Carlo draws per step of the "mc" estimator (reparameterised for Gaussian beliefs).
n_samples: 1
