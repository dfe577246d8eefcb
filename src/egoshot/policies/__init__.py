"""Visuomotor policies learned from demonstrations: a diffusion policy on object-frame point clouds and state."""
