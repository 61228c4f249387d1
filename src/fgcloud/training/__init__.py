"""Training FG-Net."""
