"""Losses: the PILCO objective on pathwise samples, with penalty and rejection."""

from torchrl_safetraj.objectives.pilco import PILCOLoss

__all__ = ["PILCOLoss"]
