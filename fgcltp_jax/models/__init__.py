"""Encoders and heads: point / image / text towers."""
