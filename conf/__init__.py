"""Hydra configs of the dbmm-rl apps, shipped as package data (``pkg://dbmm_rl.conf``)."""
