"""The trainer: the paper's networks, datasets from the shard catalog, the model registry."""
