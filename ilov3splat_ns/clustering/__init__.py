"""Instances from the Gaussians' features: the two-stage clustering (`two_stage.py`) and the file it is saved in
beside each checkpoint (`saved.py`, step-*.instances.npz)."""
