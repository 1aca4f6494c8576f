"""Settings for the whole test run (tests/ and the package's doctests)."""

import torch

# The test problems are small: intra-op threads only add synchronisation, and on a shared
# 2-core machine a busy core makes them spin (a GP fit measured 18x slower with 2 threads).
torch.set_num_threads(1)
