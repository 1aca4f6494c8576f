"""Settings for the whole test run (tests/ and the package's doctests)."""

import os

# The test problems are small: intra-op threads only add synchronisation, and on a shared
# 2-core machine a busy core makes them spin (a GP fit measured 18x slower with 2 threads).
# The variable, not only torch's setting, since a training run's `threads=None` (and every
# subprocess a test starts) takes its thread count from it: without it the first test that
# builds a `Run` set torch to all cores for the rest of the session.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)
