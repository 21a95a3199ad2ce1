"""Running under MPI (``mpiexec -n N tz3d ... --solver petsc``): rank 0 runs the command, the
other ranks serve its linear solves.

Rank 0 alone meshes, assembles, drives the contact Newton and the time stepping and writes the
outputs; the others hold only their block of each matrix's rows and take part in the PETSc
factorisations and solves rank 0 asks for (solvers/linear.py's ``petsc`` backend). So memory
beyond one process is the matrix and its factor split over the ranks, not a copy of the whole
model per rank (which put a million dofs past 24 GB on two ranks, docs/benchmarks.md), and no
rank but 0 ever opens the output folder.

The requests travel as a short row of numbers from rank 0 to every rank through a PETSc scatter
(petsc4py alone, no mpi4py). A waiting rank polls MPI; OpenMPI is asked to yield the core
while it does (``OMPI_MCA_mpi_yield_when_idle``, unless set).
"""

from __future__ import annotations

import atexit
import functools
import os
import signal
from collections.abc import Callable

import numpy as np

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
    if _launched_size() > 1:
        os.environ.setdefault("OMPI_MCA_mpi_yield_when_idle", "1")  # read by MPI_Init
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


# --- rank 0 asks, the others serve ---------------------------------------------------------

EXIT = 0
WIDTH = 12  # numbers per request: the operation, then its arguments
_handlers: dict[int, Callable[[np.ndarray], None]] = {}
_finishers: list[Callable[[], None]] = []


def register(op: int, handler: Callable[[np.ndarray], None]) -> None:
    """What a serving rank does on request ``op`` (handler gets the request's arguments)."""
    _handlers[op] = handler


def on_exit(finisher: Callable[[], None]) -> None:
    """Run ``finisher`` on every rank after the last request (in the order registered), while
    all ranks are still there: collective clean-up such as MUMPS's, which every rank must call."""
    _finishers.append(finisher)


class _Channel:
    """A row of WIDTH numbers from rank 0 to every rank: a vector held by rank 0, scattered to all."""

    def __init__(self) -> None:
        PETSc = petsc()
        comm = PETSc.COMM_WORLD
        self._PETSc = PETSc
        self._v = PETSc.Vec().createMPI((WIDTH if comm.getRank() == 0 else 0, WIDTH), comm=comm)
        self._scatter, self._all = PETSc.Scatter().toAll(self._v)

    def exchange(self, row: np.ndarray | None = None) -> np.ndarray:
        if row is not None:
            self._v.setArray(row)
        self._scatter.scatter(self._v, self._all, addv=self._PETSc.InsertMode.INSERT,
                              mode=self._PETSc.ScatterMode.FORWARD)
        return np.array(self._all.getArray(), copy=True)


@functools.cache
def _channel() -> _Channel:
    return _Channel()  # collective: rank 0 makes it with its first request, the others on serving


def request(op: int, *args: float) -> None:
    """Rank 0: ask the serving ranks to do ``op`` (nothing in one process). Rank 0 then makes the
    same collective calls itself."""
    if size() == 1:
        return
    row = np.zeros(WIDTH)
    row[0] = op
    row[1:1 + len(args)] = args
    _channel().exchange(row)


def _finish() -> None:
    """Rank 0, at exit: release the serving ranks, then the collective clean-up."""
    request(EXIT)
    _run_finishers()


def _run_finishers() -> None:
    while _finishers:
        _finishers.pop(0)()


def serve() -> None:
    """A rank other than 0: carry out rank 0's requests until it exits (their handlers are
    registered by the modules that make them: importing ``tz3d.solvers`` registers the PETSc ones). SIGINT is left to rank 0
    (mpiexec passes Ctrl-C to every rank; rank 0 then releases the others on its way out)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    channel = _channel()
    while True:
        row = channel.exchange()
        op = int(row[0])
        if op == EXIT:
            break
        _handlers[op](row[1:])
    _run_finishers()


def lead() -> bool:
    """True on the rank that runs the command (rank 0, or the only process). Under mpiexec the
    other ranks serve rank 0's solves here and then get False: their work is done."""
    if size() == 1:
        return True
    if is_root():
        atexit.register(_finish)  # after PETSc's initialisation, so it runs before PETSc finalises
        return True
    serve()
    return False
