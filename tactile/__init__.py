"""Tactile pattern augmentation (thesis chapter 6): pattern library, augmentation of part meshes,
a simulated GelSight Mini, identification by IoU (eq 6.1) and pose refinement by registration.

Algorithms only: arrays and meshes in, arrays and dataclasses out; nothing here knows drivers.
Units: the tactile image plane is in millimetres (as `drivers.types.TactileFrame`); poses handed to
the rest of the cell are in metres (SI), converted at `tactile.refine.InHandEstimate`.
"""
