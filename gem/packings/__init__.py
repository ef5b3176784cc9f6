"""Packing generators: regular lattices and the random generator with its jamming DEM."""
