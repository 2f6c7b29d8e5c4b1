"""Leaf behaviours, registered with cell.behavior.behavior."""
