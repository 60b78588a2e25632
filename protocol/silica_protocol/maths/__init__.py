"""Geometry and metrics: alignment, fusion and back-projection (paper III-C), per-frame post-processing,
the evaluation metrics (IV-D). Numpy only."""
