"""Ilov3Splat for Nerfstudio: instance-level, open-vocabulary 3D scene understanding on Gaussian Splatting."""

__version__ = "0.1.0"
