"""Re-export of :mod:`envs.distributions` (the truncated laws live with the benchmarks that use them).

>>> import torch
>>> from dbmm_rl.distributions import TruncatedNormal
>>> law = TruncatedNormal(torch.tensor(0.0), torch.tensor(1.0), torch.tensor(0.0))
>>> bool(law.log_prob(torch.tensor(-1.0)) > law.log_prob(torch.tensor(-2.0)))
True
"""
from envs.distributions import TruncatedNormal, TruncatedStudentT, student_t_log_cdf

__all__ = ["TruncatedNormal", "TruncatedStudentT", "student_t_log_cdf"]
