"""World models: the GP dynamics model, its pathwise posterior samples, reference samplers."""

from torchrl_safetraj.models.gp import GPDynamics
from torchrl_safetraj.models.pathwise import GPSamplePaths
from torchrl_safetraj.models.reference import MarginalSampler, SequentialConditioningSampler
from torchrl_safetraj.models.world_model import GPWorldModel

__all__ = [
    "GPDynamics",
    "GPSamplePaths",
    "GPWorldModel",
    "MarginalSampler",
    "SequentialConditioningSampler",
]
