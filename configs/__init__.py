"""Experiment configs (ml_collections). Run from the repo root with `python -m`."""
