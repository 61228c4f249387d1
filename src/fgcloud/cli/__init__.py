"""The fgcloud command line."""
