"""Small route modules; each exposes ``router``."""
