"""Policies: spherical ray encoding, training, evaluation and the deployment loop (arrives with
the training issue)."""
