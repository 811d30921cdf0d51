"""fedgrasp's shared library: geometry, datasets, presets, errors (and later nerf/, grasp/)."""
