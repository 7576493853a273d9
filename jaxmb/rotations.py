"""Rotations (placeholder; being written)."""
