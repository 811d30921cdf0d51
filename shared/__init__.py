"""fedgrasp's shared library: everything `server`, `client` and `scenarios` have in common, from
files and errors up to the models (nerf/, grasp/, language/), their evaluation and the studies
(ARCHITECTURE.md draws the layers)."""
