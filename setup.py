"""facepetsc: facial surgery simulation with C1 triangles on PETSc."""
from setuptools import setup

setup(
    name="facepetsc",
    version="0.1.0",
    description="Predict the face after maxillofacial surgery: C1 triangular FEM of the skin "
                "tied to the skull by CT-derived springs, assembled and solved with PETSc/MPI.",
    packages=["facepetsc", "solvers", "preprocess"],
    package_data={"solvers": ["*.opts"]},
    python_requires=">=3.9",
    # numpy, mpi4py, h5py and petsc4py come from Debian (see run/setup);
    # the rest is in run/requirements.txt.
    install_requires=[],
    entry_points={"console_scripts": ["facepetsc = facepetsc.cli:main"]},
)
