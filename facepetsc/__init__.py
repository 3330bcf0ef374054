"""facepetsc, the ground floor: core math (element, fem, mesh, cylinder, ct_frame), the
file contract (schema, results, texture), errors and log. The rooms above it install
as facepetsc.preprocess, facepetsc.solvers, facepetsc.outputs, facepetsc.bench
and facepetsc.cli (README.md, Layout)."""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("facepetsc")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "unknown"
