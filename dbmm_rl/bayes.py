"""Re-export of the discrete Bayes primitives of :mod:`envs.inference` (written once there).

>>> from dbmm_rl.bayes import bayes_update
>>> import torch
>>> bayes_update(torch.tensor([0.5, 0.5]).log(), torch.tensor([0.8, 0.2]).log())[0].exp()
tensor([0.8000, 0.2000])
"""
from envs.inference import bayes_update, exact_filter, forward_loglik, log_predict, predict

__all__ = ["bayes_update", "predict", "log_predict", "forward_loglik", "exact_filter"]
