"""The placement diagnostic (``fvla-train diagnose``): where the local visual budget should go,
measured by re-rendering candidate crops from the same recorded fisheye frames (the paper's
Sec. "Where to Place the Crops")."""
