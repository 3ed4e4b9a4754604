"""Models: occupancy grids (eq. 2), kernels (eq. 3), GP algebra (eq. 4), the NumPyro interaction
model, and the baselines (IGP, constant velocity, social force)."""
