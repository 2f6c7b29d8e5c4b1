"""Synthetic training data: bin scenes in pybullet, COCO export, parallel generation."""
