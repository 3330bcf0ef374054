"""facepetsc.solvers: the MPI side, a plan on a model -> result.h5 (README.md, Layout).

Two wings, one model each, side by side and never importing each other:
`surface/` (the C1 skin tied to the bone by springs: assembly, scene, simulate,
the Python API) and `volume/` (the volumetric reference: hex8 elasticity on
the CT's voxels, its scene, its job). Both stand on the modules here: the plan,
the MPI helpers, the solve checks, the PETSc options and log stages, the free
skin rule, the batch job's output.
"""
