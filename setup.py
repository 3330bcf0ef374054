"""facepetsc: facial surgery simulation with C1 triangles on PETSc.

The repository's top-level rooms install under the one `facepetsc` namespace
(nothing generic lands at site-packages' top level): see README.md, Layout.
"""
from setuptools import setup

VERSION = "0.2.0"

setup(
    name="facepetsc",
    version=VERSION,
    description="Predict the face after maxillofacial surgery: C1 triangular FEM of the skin "
                "tied to the skull by CT-derived springs, assembled and solved with PETSc/MPI.",
    # solvers/ holds what both models use; its two wings, surface/ and volume/, one model each
    packages=["facepetsc", "facepetsc.preprocess", "facepetsc.solvers", "facepetsc.solvers.surface",
              "facepetsc.solvers.volume", "facepetsc.outputs", "facepetsc.bench", "facepetsc.cli"],
    package_dir={"facepetsc": "facepetsc", "facepetsc.preprocess": "preprocess",
                 "facepetsc.solvers": "solvers", "facepetsc.outputs": "outputs",
                 "facepetsc.bench": "bench", "facepetsc.cli": "cli"},
    package_data={"facepetsc.solvers": ["*.opts"]},
    # 3.11: Debian 12's Python, the stack's; tomllib and the format spec's z flag (no "-0.00")
    python_requires=">=3.11",
    # What pip can install. numpy, scipy, mpi4py, h5py (MPI build) and petsc4py come from the
    # system (Debian 12: python3-petsc4py 3.18, python3-mpi4py 3.1.4, python3-h5py-mpi 3.7,
    # python3-numpy 1.24, python3-scipy 1.10; see README.md, Install): a pip build of them
    # would not match the system's MPI and PETSc. Tested ranges in run/requirements.txt.
    install_requires=[
        "pymetis",
        "opencv-python-headless<4.11",
        "pydicom>=3.0",
        "pyjpegls<1.5",
        "pylibjpeg",
        "pylibjpeg-libjpeg<2.3",
        "pylibjpeg-openjpeg<2.4",
        "SimpleITK>=2.2",
        "pyvista>=0.43",
        "vtk>=9.2",
        "matplotlib>=3.6",
        "trimesh>=4,<5",
        "plotly>=5,<8",
    ],
    extras_require={
        # the PETSc stack from PyPI, for machines without a system PETSc (not what we test)
        "petsc": ["petsc4py", "mpi4py", "h5py", "numpy", "scipy"],
        "test": ["pytest", "scikit-fem==12.*", "felupe==11.3.*", "ruff"],
        # bench/speed.py's optional peer (libigl's biharmonic solve)
        "bench": ["libigl==2.6.*"],
    },
    entry_points={"console_scripts": ["facepetsc = facepetsc.cli:main"]},
)
