"""Diffusion policy: DDPM-trained, DDIM-sampled action sequences from point clouds and state."""

from egoshot.policies.diffusion.configuration import DiffusionConfig
from egoshot.policies.diffusion.modeling import DiffusionPolicy

__all__ = ["DiffusionConfig", "DiffusionPolicy"]
