"""Hyperparameter files of the baselines (one YAML file per algorithm)."""
