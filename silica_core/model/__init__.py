"""The model: checkpoint profiles and loading, the single-step pipeline, this project's checkpoint factory, GPU accelerations."""
