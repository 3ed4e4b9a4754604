"""The IGP baseline (Trautman & Krause 2010, the ICRA 2017 paper's variant).

- :mod:`.kernels`: the per-agent GPs over time (Matern 5/2 + linear + noise);
- :mod:`.model`: the joint density of interacting paths (eq. 3 of Trautman & Krause), its
  importance-weighted samples and the goal placement.

Fitting and the predictor are in :mod:`crowdgp.inference.igp`.
"""
