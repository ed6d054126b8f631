"""Diagonal Gaussian against scipy and sample statistics."""

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from trvae_jax import distributions as D


def test_log_prob_and_entropy_match_scipy():
    rng = np.random.default_rng(0)
    mean, std = rng.normal(size=(5, 3)), np.array([0.2, 0.366, 0.5])
    a = rng.normal(size=(5, 3))
    ref = stats.norm(mean, std).logpdf(a).sum(-1)
    np.testing.assert_allclose(D.log_prob(jnp.asarray(a), jnp.asarray(mean), jnp.asarray(std)), ref, rtol=1e-5)
    np.testing.assert_allclose(D.entropy(jnp.asarray(std)), stats.norm(0, std).entropy().sum(), rtol=1e-6)


def test_samples_have_the_requested_moments():
    mean, std = jnp.asarray([1.0, -2.0]), jnp.asarray([0.5, 0.1])
    a = D.sample(jax.random.PRNGKey(0), jnp.broadcast_to(mean, (200_000, 2)), std)
    np.testing.assert_allclose(a.mean(0), mean, atol=5e-3)
    np.testing.assert_allclose(a.std(0), std, rtol=1e-2)
    z = D.reparam_latent(jax.random.PRNGKey(1), jnp.zeros((200_000, 1)), jnp.full((200_000, 1), -1.0))
    np.testing.assert_allclose(float(z.std()), np.exp(-1.0), rtol=1e-2)
