"""Evaluation, tables and plots."""
