"""Synthetic images of emitter-lit cubesats with exact ground truth."""
