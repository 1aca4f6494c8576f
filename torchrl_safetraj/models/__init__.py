"""World models: the dynamics-model interface, the GP and the ensemble, their pathwise
samples, the world-model modules of the imagined env, and reference samplers."""

from torchrl_safetraj.models.base import DynamicsModel, SamplePaths
from torchrl_safetraj.models.ensemble import EnsembleDynamics, EnsembleSamplePaths
from torchrl_safetraj.models.gp import GPDynamics
from torchrl_safetraj.models.pathwise import GPSamplePaths
from torchrl_safetraj.models.reference import MarginalSampler, SequentialConditioningSampler
from torchrl_safetraj.models.world_model import PathwiseWorldModel

__all__ = [
    "DynamicsModel",
    "EnsembleDynamics",
    "EnsembleSamplePaths",
    "GPDynamics",
    "GPSamplePaths",
    "MarginalSampler",
    "PathwiseWorldModel",
    "SamplePaths",
    "SequentialConditioningSampler",
]
