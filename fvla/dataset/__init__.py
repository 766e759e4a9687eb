"""Datasets: pretraining shards, robot fine-tuning sets, loaders, LeRobot export (arrives with
the dataset issue)."""
