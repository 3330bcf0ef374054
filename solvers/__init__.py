"""facepetsc.solvers: the PETSc system (assembly, api) and the surgery loop (plan, scene, simulate)."""
