"""The light core (issue 34): the components import and run with the core dependencies alone.

``pip install torchrl-safetraj`` installs torch, torchrl, tensordict, gpytorch, gymnasium,
numpy and scipy; the extras add the command line and trainers (``[app]``), the Panda
(``[panda]``) and Ray (``[sweep]``). The first test runs the components in a fresh interpreter
in which every extra's module is unimportable; the others check the error that names an extra,
and that ``pyproject.toml`` lists every package each part of the package imports.

An extra is hidden by ``sys.modules[name] = None``: then ``import name`` raises
``ModuleNotFoundError`` and ``importlib.util.find_spec(name)`` returns ``None``, as for a
package that is not installed (torchrl probes ``find_spec("ray")`` at import; a
``sys.meta_path`` finder that raises would break that probe, which a real absence does not).
"""

from __future__ import annotations

import ast
import functools
import importlib.metadata
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_safetraj._extras import APP_MODULES, MissingExtraError, require_app

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torchrl_safetraj"

#: modules of the extras (and of [dev] alone), none of which the core may import
EXTRA_MODULES = (
    "wandb",
    "tensorboard",
    "torch.utils.tensorboard",
    "matplotlib",
    "imageio",
    "tqdm",
    "yaml",
    "PIL",
    "pybullet",
    "pybullet_data",
    "pybullet_utils",
    "pytorch_kinematics",
    "ray",
    "botorch",
    "moviepy",
)

PANDA_MESSAGE = (
    r"the Panda task needs PyBullet and pytorch-kinematics: pip install 'torchrl-safetraj\[panda\]'"
)

# README's component snippet, grown to the whole chain: a few real transitions, the GP fit, the
# world model, the imagined env under SafetyRejection, the RBF policy, one PILCOLoss and its
# backward, a small SafetyCertificate.
CORE_SCRIPT = """
import json, sys
BLOCKED = {blocked!r}
for name in BLOCKED:
    sys.modules[name] = None  # as if not installed

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv

import torchrl_safetraj
import torchrl_safetraj.envs, torchrl_safetraj.models, torchrl_safetraj.modules
import torchrl_safetraj.objectives, torchrl_safetraj.safety, torchrl_safetraj.tasks
import torchrl_safetraj.transforms
from torchrl_safetraj import (
    GPDynamics, PathwiseModelEnv, PathwiseWorldModel, PILCOLoss, RBFPolicy, SafetyRejection,
)
from torchrl_safetraj.safety import SafetyCertificate
from torchrl_safetraj.tasks import get_task

torch.manual_seed(0)
task = get_task("cartpole")
env = gymnasium.make("SafeCartPole-v0")
env.action_space.seed(0)
x, _ = env.reset(seed=0)
obs, act, nxt = [], [], []
for _ in range(40):
    u = env.action_space.sample()
    x_next, _, terminated, truncated, _ = env.step(u)
    obs.append(x), act.append(u), nxt.append(x_next)
    x = env.reset()[0] if terminated or truncated else x_next
as64 = lambda rows: torch.as_tensor(np.stack(rows), dtype=torch.float64)
data = TensorDict(
    {{"observation": as64(obs), "action": as64(act), ("next", "observation"): as64(nxt)}}, [40]
)
gp = GPDynamics(task.obs_dim, task.action_dim).fit(data)
model_env = TransformedEnv(
    PathwiseModelEnv(PathwiseWorldModel(gp), task=task, num_paths=8),
    SafetyRejection(task.violation),
)
policy = RBFPolicy.for_task(task, num_centers=5, init_weight_std=0.3, init_lengthscale=1.0)
policy = policy.to(gp.dtype)
actor = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
out = PILCOLoss(actor, model_env, horizon=10, mode="penalty")(None)
out["loss_objective"].backward()
grads = [p.grad for p in policy.parameters() if p.requires_grad]
certificate = SafetyCertificate(gp, task, rollouts=16, chunk=16, horizon=10)(actor)
loaded = [
    name for name, module in sys.modules.items()
    if module is not None and any(name == b or name.startswith(b + ".") for b in BLOCKED)
]
print(json.dumps({{
    "loss": float(out["loss_objective"].detach()),
    "grads": len(grads),
    "grads_finite": all(g is not None and bool(torch.isfinite(g).all()) for g in grads),
    "violation_bound": certificate.bound,
    "loaded": loaded,
}}))
"""


def test_core_runs_without_the_extras():
    """Every core subpackage imports, and README's chain runs, with no extra importable."""
    script = CORE_SCRIPT.format(blocked=EXTRA_MODULES)
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["loaded"] == []
    assert report["grads"] > 0 and report["grads_finite"]
    assert 0.0 <= report["violation_bound"] <= 1.0
    assert report["loss"] == pytest.approx(report["loss"])  # a number, not NaN


def _hide(monkeypatch, *modules: str) -> None:
    """Makes ``modules`` unimportable for this test (``sys.modules`` restored afterwards)."""
    for name in modules:
        monkeypatch.setitem(sys.modules, name, None)


def test_panda_env_without_the_extra_names_it(monkeypatch):
    import gymnasium

    import torchrl_safetraj.envs  # noqa: F401  (registers the ids)

    _hide(monkeypatch, "pybullet", "pybullet_data", "pybullet_utils", "pytorch_kinematics")
    for module in ("torchrl_safetraj.envs.panda", "torchrl_safetraj.tasks.panda"):
        monkeypatch.delitem(sys.modules, module, raising=False)
    with pytest.raises(MissingExtraError, match=PANDA_MESSAGE) as caught:
        gymnasium.make("SafePandaReach-v0")
    assert isinstance(caught.value, ImportError) and caught.value.name == "pybullet"


def test_require_app_names_the_extra(monkeypatch):
    require_app()  # the dev install has every package of [app]
    _hide(monkeypatch, "yaml", "wandb")
    with pytest.raises(SystemExit, match=r"^safetraj: .*\(missing: wandb, pyyaml\): ") as caught:
        require_app()
    assert str(caught.value).endswith("pip install 'torchrl-safetraj[app]'")


# --- pyproject.toml lists what each part imports ---------------------------------------------


def _normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirements(project: dict, extra: str | None = None) -> set[str]:
    """The distributions of the core (``extra=None``) or of an extra, self-references expanded."""
    from packaging.requirements import Requirement

    listed = project["dependencies"] if extra is None else project["optional-dependencies"][extra]
    names = set()
    for line in listed:
        requirement = Requirement(line)
        if _normalise(requirement.name) == _normalise(project["name"]):
            for inner in requirement.extras:
                names |= _requirements(project, inner)
        else:
            names.add(_normalise(requirement.name))
    return names


@functools.cache
def _providers() -> dict[str, list[str]]:
    return importlib.metadata.packages_distributions()


def _imported_distributions(path: Path) -> dict[str, set[str]]:
    """Distribution -> top-level modules of it that ``path`` imports (anywhere in the file)."""
    providers = _providers()
    found: dict[str, set[str]] = {}
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            tops = [alias.name.split(".")[0] for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            tops = [node.module.split(".")[0]]
        else:
            continue
        for top in tops:
            if top in sys.stdlib_module_names or top == "torchrl_safetraj" or top == "__future__":
                continue
            assert top in providers, (
                f"{path.name} imports {top}, which no installed package provides"
            )
            for dist in providers[top]:
                found.setdefault(_normalise(dist), set()).add(top)
    return found


def test_pyproject_lists_every_import():
    """Core modules import only core dependencies; the Panda modules add [panda]; the command
    line and trainers add [app] and [sweep]; APP_MODULES is the [app] extra."""
    tomllib = pytest.importorskip("tomllib")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = _requirements(project)
    allowed = {
        "panda": core | _requirements(project, "panda"),
        "app": core | _requirements(project, "app") | _requirements(project, "sweep"),
    }
    part_of = {"envs/panda.py": "panda", "tasks/panda.py": "panda", "cli.py": "app"}
    unlisted = []
    for path in sorted(PACKAGE.rglob("*.py")):
        relative = path.relative_to(PACKAGE).as_posix()
        part = "app" if relative.startswith("trainers/") else part_of.get(relative, "core")
        for dist, modules in _imported_distributions(path).items():
            if dist not in allowed.get(part, core):
                unlisted.append(f"{relative} ({part}) imports {sorted(modules)} of {dist}")
    assert unlisted == []
    assert {_normalise(d) for d in APP_MODULES.values()} == _requirements(project, "app")


def test_panda_task_without_the_extra_names_it(monkeypatch):
    from torchrl_safetraj.tasks import get_task

    _hide(monkeypatch, "pybullet_data", "pytorch_kinematics")
    monkeypatch.delitem(sys.modules, "torchrl_safetraj.tasks.panda", raising=False)
    with pytest.raises(ImportError, match=PANDA_MESSAGE):
        get_task("panda")


def test_the_command_without_the_app_extra_says_one_line():
    """``safetraj`` (``python -m torchrl_safetraj``) with ``[app]`` missing: one line, code 1."""
    script = (
        "import runpy, sys\n"
        "for name in ('yaml', 'wandb', 'ray'):\n"  # ray (of [sweep]) needs yaml
        "    sys.modules[name] = None\n"
        "sys.argv = ['safetraj', '--help']\n"
        "runpy.run_module('torchrl_safetraj', run_name='__main__')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == [
        "safetraj: the command line needs the [app] extra (missing: wandb, pyyaml): "
        "pip install 'torchrl-safetraj[app]'"
    ]
