"""Running under MPI (``mpiexec -n N tz3d ... --solver petsc``): which rank this is, and PETSc.

Every rank runs the whole command: the same site, mesh and assembly (deterministic, so the
ranks hold identical matrices), and the linear solves are collective through the ``petsc``
backend (solvers/linear.py), which gathers each solution to every rank. Only rank 0 writes
outputs; the others write into a private scratch folder that is removed when they exit, so
that no rank ever leaves a partial file in the output folder (cli.py).
"""

from __future__ import annotations

import functools
import os

PETSC_HINT = ("the 'petsc' backend needs petsc4py: `make petsc` installs Debian's PETSc and builds petsc4py "
              "against it into the project's venv (README, Running on more cores)")


@functools.cache
def petsc():
    """petsc4py's PETSc module, initialised once per process without the command line's
    arguments (they are tz3d's); PETSc options come from the PETSC_OPTIONS environment
    variable, e.g. ``PETSC_OPTIONS="-tz3d_ksp_monitor"`` (solvers/linear.py)."""
    try:
        import petsc4py
    except ImportError:
        raise RuntimeError(PETSC_HINT) from None
    petsc4py.init([])
    from petsc4py import PETSc

    return PETSc


def petsc_available() -> bool:
    try:
        import petsc4py  # noqa: F401
    except ImportError:
        return False
    return True


def _launched_size() -> int:
    """The number of ranks the launcher started (OpenMPI, MPICH/Hydra, Slurm), without importing MPI."""
    for key in ("OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_SIZE", "SLURM_NTASKS"):
        if os.environ.get(key, "").isdigit():
            return int(os.environ[key])
    return 1


def rank() -> int:
    """This process's MPI rank (0 outside mpiexec)."""
    if _launched_size() == 1:
        return 0
    return petsc().COMM_WORLD.getRank()


def size() -> int:
    return 1 if _launched_size() == 1 else petsc().COMM_WORLD.getSize()


def is_root() -> bool:
    return rank() == 0


def barrier() -> None:
    """Wait for every rank (nothing outside mpiexec)."""
    if _launched_size() > 1:
        petsc().COMM_WORLD.barrier()
