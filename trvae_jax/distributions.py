"""Diagonal Gaussian policy distribution (spec §3.4): no tanh squashing, actions not clipped."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

_HALF_LOG_2PI = 0.5 * float(np.log(2.0 * np.pi))


def sample(key: Array, mean: Array, std: Array) -> Array:
    """a ~ N(mean, std^2); mean [..., A], std [A] or [..., A]."""
    return mean + std * jax.random.normal(key, mean.shape, mean.dtype)


def log_prob_per_dim(action: Array, mean: Array, std: Array) -> Array:
    """log N(a_j; mean_j, std_j) for every action dimension: [..., A]."""
    z = (action - mean) / std
    return -0.5 * z * z - jnp.log(std) - _HALF_LOG_2PI


def log_prob(action: Array, mean: Array, std: Array) -> Array:
    """log pi(a), summed over the action axis: [..., A] -> [...]."""
    return jnp.sum(log_prob_per_dim(action, mean, std), axis=-1)


def entropy_per_dim(std: Array) -> Array:
    """0.5 + 0.5 log(2 pi) + log std_j for every dimension."""
    return 0.5 + _HALF_LOG_2PI + jnp.log(std)


def entropy(std: Array) -> Array:
    """sum_j 0.5 + 0.5 log(2 pi) + log std_j, over the last axis."""
    return jnp.sum(entropy_per_dim(std), axis=-1)


def reparam_latent(key: Array, mean: Array, log_std: Array) -> Array:
    """z = mu + sigma * eps for the VAE/TRVAE posterior (spec §3.9)."""
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
