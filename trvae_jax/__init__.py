"""trvae_jax: MAPPO + MA-TRVAE in JAX. ``from trvae_jax.losses import ...`` for the losses."""

from trvae_jax import losses

__version__ = "0.1.0"
__all__ = ["losses", "__version__"]
