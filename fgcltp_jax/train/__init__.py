"""Training: objectives (paper IV-C/D), the optimiser with partial fine-tuning, the loop, checkpoints.

``restore(workdir) -> (model, params, config)`` reads a trained run back for evaluation.
"""

from fgcltp_jax.train.runs import restore

__all__ = ["restore"]
