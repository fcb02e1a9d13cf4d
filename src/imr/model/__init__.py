"""The IMR model: a pure nn.Module mapping a `Batch` to a `Prediction`."""

from imr.model.config import ModelConfig
from imr.model.imr import IMR

__all__ = ["IMR", "ModelConfig"]
