"""ufl-smooth: finite-element elliptic smoothing of 2D and 3D meshes (Hansen et al.) in FEniCSx."""

import mpi4py.MPI  # noqa: F401  (must precede dolfinx: it loads the MPI library)

from ufl_smooth.smooth import SmoothingError, SmoothingWarning, SmoothResult, smooth

__all__ = ["SmoothResult", "SmoothingError", "SmoothingWarning", "smooth"]
__version__ = "0.1.0"
