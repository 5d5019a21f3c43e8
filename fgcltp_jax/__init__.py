"""fgcltp-jax: fine-grained contrastive language-tactile pretraining in JAX, with the Contact3D-Sim data engine."""

__version__ = "0.1.0"
