"""Offline evaluation over recorded scenes and the simulated clutter-removal trials."""
