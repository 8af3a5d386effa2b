"""Procedural inputs so the demo, CI and the experiments need no downloads: people, HDRIs, and the meshes that once broke the geometry maps."""
