"""torchrl-safetraj: safe model-based RL with pathwise GP world models, for TorchRL.

The components snap into ordinary TorchRL scripts: a world model
(:class:`PathwiseWorldModel` of a :class:`GPDynamics`, or of any dynamics model such as
:class:`EnsembleDynamics`), the imagined env (:class:`PathwiseModelEnv`), the constraint
transform (:class:`SafetyRejection`), the soft-horizon transform (:class:`GradientDecay`),
the PILCO loss (:class:`PILCOLoss`, which rolls the env out with :class:`FusedRollout`) and the RBF policy (:class:`RBFPolicy`, optionally with a
:class:`GoalFeedback`); :class:`GPDynamics` is the GP dynamics model they are built on.
"""

from torchrl_safetraj.envs.fused_rollout import FusedRollout
from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models.ensemble import EnsembleDynamics
from torchrl_safetraj.models.gp import GPDynamics
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.modules.feedback import GoalFeedback
from torchrl_safetraj.modules.rbf import RBFPolicy
from torchrl_safetraj.objectives.pilco import PILCOLoss
from torchrl_safetraj.transforms.gradient import GradientDecay
from torchrl_safetraj.transforms.safety import SafetyRejection

__all__ = [
    "EnsembleDynamics",
    "FusedRollout",
    "GPDynamics",
    "GoalFeedback",
    "GradientDecay",
    "PILCOLoss",
    "PathwiseModelEnv",
    "PathwiseWorldModel",
    "RBFPolicy",
    "SafetyRejection",
]
