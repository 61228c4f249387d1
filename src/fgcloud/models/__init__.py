"""FG-Net models: architecture, registry, inputs, losses."""
