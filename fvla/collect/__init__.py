"""Recordings: the raw folder layout, ingest, capture, robot recordings and the synthetic
world. For now: ray-cast fisheye images of scenes with known geometry (``scene``)."""
