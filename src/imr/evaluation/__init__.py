"""Evaluation: the forecast metrics (numpy and torch, one definition each) and scoring of prediction files."""
