"""Fitting and predicting with crowdgp's own model (:mod:`crowdgp.models.motion_gp`).

- :mod:`.prior_fit`: training windows of the observed past and the MAP fit of the motion prior;
- :mod:`.prior_nuts`: NUTS of the motion prior on the magnitude-adjusted composite likelihood and
  its posterior file (``motion_posterior.nc``);
- :mod:`.correction_fit`: training pairs and the MAP fit of the GP correction;
- :mod:`.rollout`: goal inference and the joint Monte Carlo rollout (Algorithm 1 with this model);
- :mod:`.predictor`: the ``crowdgp`` and ``crowdgp_nuts`` methods;
- :mod:`.recalibrated_predictor`: ``crowdgp_cal`` and ``crowdgp_nuts_cal``;
- :mod:`.model_file`: the fitted model as a netCDF file (``crowdgp fit --method crowdgp``).
"""
