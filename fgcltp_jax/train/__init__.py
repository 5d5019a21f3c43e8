"""Training objectives (paper IV-C/D) and the optimiser with partial fine-tuning."""
