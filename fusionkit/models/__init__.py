"""Measurement and process models (pure functions)."""
