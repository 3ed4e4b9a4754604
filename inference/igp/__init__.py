"""Fitting the IGP baseline (:mod:`.fit`: type-II ML of the time GPs and the goal rule) and its
predictor (:mod:`.predictor`, the ``igp`` method). The model is :mod:`crowdgp.models.igp`.
"""
