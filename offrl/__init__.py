"""Shared pieces of every algorithm in this project: datasets, environments, evaluation, networks,
configuration, logging, checkpoints and the training loop."""
