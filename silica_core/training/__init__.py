"""Training: synthetic glass scenes, folder datasets, the joint training loop and its export."""
