"""Verification helpers: strategies, gradient checks and reference comparisons."""
