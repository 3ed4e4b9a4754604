"""The NumPyro predictive wrapper of the simulator gives the simulator's own numbers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer import Predictive
from numpyro.infer.util import log_density

from crowdgp.inference.crowd import observe_crowd
from crowdgp.inference.features import crowd_features
from crowdgp.inference.rollout import simulate, trajectory_model
from crowdgp.models.gp import Hyper
from crowdgp.models.interaction import interaction_model
from scenes import straight_tracks, write_scene


def _hyper(num_goals=4, num_cells=16, seed=0):
    rng = np.random.default_rng(seed)
    return Hyper(
        sigma_f=jnp.asarray(rng.uniform(1, 3, (num_goals, 2))),
        lengthscale=jnp.asarray(rng.uniform(0.5, 3, (num_goals, 2, num_cells))),
        sigma_n=jnp.asarray(rng.uniform(1, 2, (num_goals, 2))),
        mean=jnp.asarray(rng.normal(0, 5, (num_goals, 2))),
    )


def test_predictive_with_one_draw_equals_simulate(tmp_path):
    from crowdgp.scene import read_scene

    tracks, starts = straight_tracks(num=5, length=10)
    scene = read_scene(write_scene(tmp_path / "s", tracks, starts))
    crowd = observe_crowd(scene, int(scene.frames[8]))
    feats = jax.tree.map(jnp.asarray, crowd_features(crowd, 4, 80.0)._replace(num_agents=0))
    h = _hyper()
    draws = {k: v[None] for k, v in h._asdict().items()}
    kwargs = dict(num_goals=4, num_cells=16, horizon=4, num_samples=6)
    key = jax.random.key(3)
    pred = Predictive(trajectory_model, posterior_samples=draws, return_sites=["samples", "goal_posterior"])
    out = pred(key, feats, **kwargs)
    # Predictive splits its key once per draw; reproduce the key the model saw
    seen = {}

    def capture(feats_, **kw):
        import numpyro

        seen["key"] = numpyro.prng_key()

    Predictive(capture, posterior_samples=draws)(key, feats, **{k: v for k, v in kwargs.items()})
    direct = simulate(jax.tree.map(lambda a: a[None], h), feats, seen["key"], horizon=4, num_samples=6)
    np.testing.assert_allclose(np.asarray(out["samples"][0]), np.asarray(direct.samples), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out["goal_posterior"][0]), np.asarray(direct.goal_posterior), atol=1e-12)


def test_hyperparameter_sites_match_the_fitted_model():
    """The predictive model and the interaction model share site names, shapes and priors."""
    h = _hyper()
    params = h._asdict()
    lp_traj, tr = log_density(lambda: __import__("crowdgp.models.interaction", fromlist=["x"]).sample_hyper(4, 16), (), {}, params)
    names = {k for k, v in tr.items() if v["type"] == "sample"}
    assert names == {"sigma_f", "lengthscale", "sigma_n", "mean"}
    from crowdgp.models.gp import collapse_pairs

    rng = np.random.default_rng(1)
    x = rng.integers(0, 2, (30, 16)).astype(float)
    pairs = collapse_pairs(x, rng.normal(size=30), np.arange(30) // 5)
    batched = jax.tree.map(lambda a: jnp.broadcast_to(a, (4, 2) + a.shape), pairs)
    lp_model, tr2 = log_density(interaction_model, batched, {"prior": "weak"}, params)
    lik = tr2["velocity"]["fn"].log_prob(tr2["velocity"]["value"]).sum()
    np.testing.assert_allclose(float(lp_model - lik), float(lp_traj), rtol=1e-10)
