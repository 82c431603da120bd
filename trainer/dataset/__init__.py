"""Datasets from recorded shards (the catalog's committed and recovered episodes) in the batch contract.

episode     a shard decoded once into per-stream arrays (images at a view size); the decode cache
            M2R_HOME/cache/<shard sha256>-<view size>px.safetensors
steps       alignment at the control rate: per subtask, one step per 1/rate_hz with the latest sample of
            every stream, the acting arm's calibrated state, the F/T window, Δ state to the next step
torch_data  StepDataset: one subtask's steps, normalised, uint8 images, the fovea around the recorded gaze
build       build_corpus(home, profile, subtasks) → train/val datasets per subtask, normalisation stats,
            provenance; the seeded, stable 90/10 split by episode; the label sources
"""
