"""Network layers (no I/O, no CLI)."""
