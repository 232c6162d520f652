"""Particle geometry: shapes as closed meshes (:mod:`.shapes`) and rigid clumps of overlapping
spheres generated from them (:mod:`.clumps`). Below the DEM, above materials; no Numba here."""
