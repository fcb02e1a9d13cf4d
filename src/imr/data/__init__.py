"""Data layer: readers (AV2, synthetic world, ETH/UCY) into `Scene`, the cache, and batches."""
