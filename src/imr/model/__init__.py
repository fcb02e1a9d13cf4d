"""The IMR model: a pure nn.Module mapping a `Batch` to a `Prediction`."""
