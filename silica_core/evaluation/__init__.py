"""Evaluation: the paper's tables on a folder dataset, and the pictures of it."""
