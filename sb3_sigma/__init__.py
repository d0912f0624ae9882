"""sb3-sigma: independent DQN learners for Dec-POMDPs conditioned on the plan-time sufficient
statistic sigma_t (i-DQN, sigma-DQN, sigma-delta-DQN), on stable-baselines3.

Importing the package asks MKL, torch's BLAS on x86 CPUs, for conditional numerical
reproducibility (``MKL_CBWR=AVX2,STRICT``, unless the environment sets ``MKL_CBWR`` already):
its matrix products then give the same bits whatever the memory alignment of their operands
(on MKL's AVX2 code path; torch's own elementwise and reduction kernels are not covered).
Without it, on an AMD EPYC, seed k of a seed-batched
learner (its slice of the stacked weights, at an odd offset) got other last bits from ``baddbmm``
than the same seed alone, so a batched seed drifted from its lone run; measured at no cost in
speed. MKL reads the setting at its first call: import ``sb3_sigma`` before computing with torch,
or set ``MKL_CBWR`` in the environment.
"""

import os

os.environ.setdefault("MKL_CBWR", "AVX2,STRICT")
