"""Tiled inference shared by segment, evaluate and validation."""
