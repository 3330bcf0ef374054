"""facepetsc.solvers.volume: the volumetric reference (DESIGN.md 2.7; docs/surgery.md).

Small-strain elasticity of the soft tissue on the CT's voxels (elasticity:
VoxelElasticity, hex8 on a PETSc DMDA), the plan on a model's label volume
(scene: VolumeScene) and its batch job (simulate: `simulate --model volume`).
It never imports facepetsc.solvers.surface.
"""
