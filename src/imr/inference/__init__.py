"""Inference: checkpoints, `predict` into prediction files, baselines, ensembles, AV2 submissions."""
