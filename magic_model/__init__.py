"""MAGiC and its baselines trained from the snare-feat feature store.

Modules: `data` (SNARE dataset over one encoder group of the store), `models` (MAGiC, ablations,
MATCH, zero-shot), `train` (training loop with exact resume), `evaluate` (accuracy, leaderboard
predictions), `sweep` (seed sweeps and Welch's t-test comparisons), `plots` (training curves).
"""
