"""Training: the run config, the loss, the optimiser, the LightningModule and DataModule, `train`."""
