# Sourced by the run/ scripts: the venv and OpenMPI's settings for root.
here=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="${FACEPETSC_VENV:-$here/.venv}"
export PATH="$venv/bin:$PATH"
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
export OMPI_MCA_rmaps_base_oversubscribe=1
# one BLAS thread per MPI rank: two ranks on two cores
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
export PYTHONDONTWRITEBYTECODE=1
