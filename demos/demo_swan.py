# # Untangling the swan
#
# The swan grid of Knupp and Steinberg's "Rogue's gallery" is the transfinite interpolation
# (TFI) of four curves: a concave top and a convex right side close together. Its TFI folds
# (12-18 cells inverted at 21 x 21 nodes). This demo smooths it with the default settings
# (neighbour target metric, continuous ghosts, Picard/Newton switch), writes the result as
# gmsh files and draws both meshes.

# +
import os
import pathlib

from mpi4py import MPI

import ufl_smooth
from ufl_smooth import gallery
from ufl_smooth.io import write_new_msh
from ufl_smooth.plot import before_after

n = int(os.environ.get("UFL_SMOOTH_DEMO_N", "21"))
out = pathlib.Path(os.environ.get("UFL_SMOOTH_OUT", "out"))
out.mkdir(parents=True, exist_ok=True)
mesh = gallery.swan(n)
# -

# Smooth, printing one line per iteration.


# +
def progress(iteration, fnorm, nsf, inverted):
    if MPI.COMM_WORLD.rank == 0:
        print(f"it {iteration:3d}  |F| {fnorm:.3e}  NSF {nsf:.4f}  inverted {inverted}")


result = ufl_smooth.smooth(mesh, monitor=progress)
assert result.converged and result.inverted_cells_after == 0
# -

# Save the input and the smoothed mesh, and a picture (inverted cells in red).

# +
write_new_msh(mesh, out / "swan.msh")
write_new_msh(result.mesh, out / "swan_smoothed.msh")
if MPI.COMM_WORLD.size == 1:
    before_after(mesh, result.mesh, out / "swan.png",
                 titles=(f"swan TFI {n}x{n}", f"smoothed, NSF {result.nsf_history[-1]:.4f}"))
if MPI.COMM_WORLD.rank == 0:
    print(f"{result.iterations} iterations ({result.linear_solves} linear solves), "
          f"steps {' '.join(result.steps)}")
    print(f"wrote {out / 'swan.msh'}, {out / 'swan_smoothed.msh'} and {out / 'swan.png'}")
# -
