"""Perception for powdered parts: artificial powder, synthetic data, Mask R-CNN (thesis chapter 4)."""
