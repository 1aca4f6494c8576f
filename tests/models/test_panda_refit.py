"""The Panda's late collapse on the data where it happened (docs/panda_model.md#late-collapse).

``data/panda_seed1_episode13.pt`` is the checkpoint of ``safetraj train --task panda --seed 1``
under the defaults before the fix (``--no-gp-restart --init-weight-std 0.3``) after policy
episode 13: 750 real transitions, the GP fitted on the first 700 and the policy that ran
episode 13 (written by ``benchmarks/panda_refit.py --export``). Its next update, a warm-started
refit on all 750, had gradient norms of up to 3.6e18 and the policy stopped reaching.
``benchmarks/panda_refit.py`` holds the measurement (loaded from its path, ``benchmarks`` is
not a package).
"""

import importlib.util
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_safetraj.models import GPDynamics
from torchrl_safetraj.modules import RBFPolicy
from torchrl_safetraj.tasks import get_task

_SPEC = importlib.util.spec_from_file_location(
    "panda_refit", Path(__file__).parents[2] / "benchmarks" / "panda_refit.py"
)
panda_refit = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(panda_refit)

FIXTURE = Path(__file__).parent / "data" / "panda_seed1_episode13.pt"


@pytest.fixture(scope="module")
def checkpoint():
    saved = torch.load(FIXTURE, weights_only=True)
    task = get_task("panda")
    policy = RBFPolicy.for_task(task)
    policy.load_state_dict(saved["policy"])
    data = TensorDict(saved["data"], batch_size=[750])
    return task, saved["gp"], policy, data


@pytest.mark.slow
@pytest.mark.parametrize("restart", [False, True])
def test_the_refit_that_exploded_the_gradients_and_its_fix(checkpoint, restart):
    """Warm-started alone (the old Panda default) the refit's paths stretch a perturbation by
    up to ~10 per step and one path's return gradient exceeds 1e4 (measured: 1.8e8); with a
    fit from scratch beside it, kept per output where it scores better, the largest is below
    10 (measured: 0.36) and no output scores worse than the warm start's."""
    task, gp_state, policy, data = checkpoint
    gp = GPDynamics(14, 7, mean="linear", min_lengthscale=0.5, restart=restart)
    gp.load_state_dict(gp_state)
    assert gp.num_data == 700
    warm = GPDynamics(14, 7, mean="linear", min_lengthscale=0.5, restart=False)
    warm.load_state_dict(gp_state)
    gp.fit(data)
    loop = panda_refit.closed_loop(gp, policy, task, num_paths=20, seed=0)
    if restart:
        assert loop["grad_max"] < 10.0 and loop["log_product"] < 2.0
        warm.fit(data)
        ours = [loss for *_, loss in panda_refit.output_report(gp, gp, data)]
        theirs = [loss for *_, loss in panda_refit.output_report(warm, gp, data)]
        assert all(a <= b + 1e-9 for a, b in zip(ours, theirs, strict=True))
    else:
        assert loop["grad_max"] > 1e4 and loop["log_product"] > 5.0
