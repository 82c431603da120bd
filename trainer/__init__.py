"""The trainer: the paper's networks, a model-agnostic training loop, the signed model registry.

batch         the batch contract between datasets and networks (keys, shapes, coordinates)
networks/     one file per network, config dataclass at the top; build_network(kind, config)
policy_spec   (subtask, ablation) → which networks are trained and how they are chained
profiles      paper | cpu | smoke: image sizes, widths, optimiser settings
loop          train(model, train_data, val_data, LoopConfig): RAdam, tqdm, checkpoints, DDP
pipeline      train_policy(per-subtask data, profile) → publish_policy(...) → a registry version
policy        Policy(loaded_version).act(subtask, view, state7, wrench): the inference chain
normalization per-feature mean/std (normalization.json)
registry/     immutable signed versions, aliases, `m2r models`, announcements, Zenoh serve/fetch
synthetic     learnable synthetic steps; `python -m trainer.synthetic` (the torchrun/DDP check)
dist          the process's place in a torchrun job
dataset/      recorded shards → per-subtask steps at the control rate (decode cache, split, provenance)
labels/       the global/local labelling workflow for real data (`m2r label`)
evaluate      zero-motion baselines, scoring a version on today's validation split, the regression gate
jobs          one training job: datasets → train_policy → a signed version (`m2r train`, the service)
train_cli     `m2r train` (also `torchrun -m trainer.train_cli` for DDP)
service       the retraining service `m2r trainer` (service_cli), configured by settings.TrainerSettings
"""
