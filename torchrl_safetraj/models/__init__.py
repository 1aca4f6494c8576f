"""World models: the GP dynamics model, its pathwise posterior samples, reference samplers."""

from torchrl_safetraj.models.gp import GPDynamics
from torchrl_safetraj.models.pathwise import GPSamplePaths

__all__ = ["GPDynamics", "GPSamplePaths"]
