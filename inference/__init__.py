"""Inference: MAP / type-II ML fits, goal inference (eq. 5), joint Monte Carlo prediction
(eqs. 6-8, Algorithm 1), and the predictor interface every method implements."""
