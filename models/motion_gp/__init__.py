"""crowdgp's own model (the ``crowdgp`` method family): a damped-velocity motion prior with the
paper's GP as a correction, and online recalibration of its samples.

- :mod:`.prior`: the damped (Ornstein-Uhlenbeck) velocity process in the heading frame, its Kalman
  filter over the observed history and the closed-form predictive moments; the NumPyro
  ``motion_model`` whose observed site is the composite likelihood of training windows.
- :mod:`.correction`: the heading-frame GP on the velocity change (DTC sparse GP, SE-ARD); its
  mean, times ``gp_gain``, bends the prior's velocity.
- :mod:`.inputs`: an agent's observed past -> the model's inputs (mean velocity, heading frame,
  the filter's history), shared by training and prediction;
- :mod:`.options`: :class:`~.options.MotionGPOptions` and :class:`~.options.RecalibrationOptions`,
  read from ``Config``'s ``motion_gp_*`` / ``recalibration_*`` keys;
- :mod:`.recalibration`: HDR levels under a Gaussian reference, the Dirichlet-process calibration
  map and the radial remap of the samples (``crowdgp_cal``).

Fitting, the rollout and the predictors are in :mod:`crowdgp.inference.motion_gp`.
"""
