"""Swappable algorithms, each kind with a small explicit registry."""
