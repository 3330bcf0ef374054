"""facepetsc.solvers.surface: the surface model (DESIGN.md 2.4-2.7).

The C1 skin (facepetsc.element) assembled over MPI (partition, assembly:
FEMSystem; structure: the singular systems it refuses before the solve), the
plan on a model (initialisation, scene: Scene; spring_system, tissue_rays:
the tissue springs), the batch job (simulate: the step loop) and the Python API (api:
solve). It never imports facepetsc.solvers.volume.
"""
