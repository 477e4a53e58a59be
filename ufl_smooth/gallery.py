"""Test grids: the paper's transfinite grids and simple reference meshes (DESIGN.md section 5)."""

import numpy as np
from mpi4py import MPI

from ufl_smooth.meshes import create_mesh, split_quads, structured_quads, transfinite


def _curve(fx, fy):
    """A parametric curve as an array function."""
    return lambda u: np.stack(np.broadcast_arrays(fx(u), fy(u)), axis=-1).astype(float)


def swan_nodes(n: int = 21) -> np.ndarray:
    """The swan TFI grid of Knupp and Steinberg, n x n nodes (folded for n >= 11)."""
    return transfinite(
        _curve(lambda s: s, lambda s: 0 * s),
        _curve(lambda s: s, lambda s: 1 - 3 * s + 3 * s**2),
        _curve(lambda t: 0 * t, lambda t: t),
        _curve(lambda t: 1 + 2 * t - 2 * t**2, lambda t: t),
        n, n,
    )


def chevron_nodes(n: int = 20) -> np.ndarray:
    """The chevron TFI grid, n x n nodes."""
    return transfinite(
        _curve(lambda s: s, lambda s: np.abs(s - 0.5) - 0.5),
        _curve(lambda s: s, lambda s: np.abs(s - 0.5) + 0.5),
        _curve(lambda t: 0 * t, lambda t: t),
        _curve(lambda t: 1 + 0 * t, lambda t: t),
        n, n,
    )


def swan(n: int = 21, comm: MPI.Comm = MPI.COMM_WORLD):
    """The swan TFI quadrilateral mesh."""
    return create_mesh(comm, structured_quads(n, n), swan_nodes(n), "quadrilateral")


def chevron(n: int = 20, comm: MPI.Comm = MPI.COMM_WORLD):
    """The chevron TFI quadrilateral mesh."""
    return create_mesh(comm, structured_quads(n, n), chevron_nodes(n), "quadrilateral")


def unit_square_nodes(n: int) -> np.ndarray:
    """Nodes of a uniform n x n grid on the unit square."""
    s = np.linspace(0.0, 1.0, n)
    X, Y = np.meshgrid(s, s, indexing="xy")
    return np.stack([X.ravel(), Y.ravel()], axis=1)


def perturbed_square_nodes(n: int, amplitude: float = 0.3, seed: int = 0) -> np.ndarray:
    """A uniform grid with interior nodes moved at random by up to ``amplitude`` of the spacing."""
    x = unit_square_nodes(n)
    rng = np.random.default_rng(seed)
    interior = np.all((x > 1e-12) & (x < 1 - 1e-12), axis=1)
    x[interior] += amplitude / (n - 1) * rng.uniform(-1, 1, size=(interior.sum(), 2))
    return x


def perturbed_square(
    n: int = 21, cell: str = "quadrilateral", amplitude: float = 0.3, seed: int = 0,
    comm: MPI.Comm = MPI.COMM_WORLD,
):
    """A randomly perturbed grid of the unit square, quadrilaterals or right triangles."""
    quads = structured_quads(n, n)
    cells = quads if cell == "quadrilateral" else split_quads(quads)
    return create_mesh(comm, cells, perturbed_square_nodes(n, amplitude, seed), cell)


def uniform_square(n: int = 11, cell: str = "quadrilateral", comm: MPI.Comm = MPI.COMM_WORLD):
    """A uniform grid of the unit square, quadrilaterals or right triangles."""
    return perturbed_square(n, cell, amplitude=0.0, comm=comm)


def equilateral_nodes(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and triangles of a patch of equilateral triangles (rows shifted by half a side)."""
    j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    x = np.stack([i + 0.5 * (j % 2), j * np.sqrt(3) / 2], axis=-1).reshape(-1, 2).astype(float)
    cells = []
    for row in range(ny - 1):
        for col in range(nx - 1):
            a, b = row * nx + col, row * nx + col + 1
            c, d = a + nx, b + nx
            cells += [[a, b, c], [b, d, c]] if row % 2 == 0 else [[a, b, d], [a, d, c]]
    return x, np.array(cells)


def equilateral(nx: int = 9, ny: int = 9, comm: MPI.Comm = MPI.COMM_WORLD):
    """A mesh of equilateral triangles."""
    x, cells = equilateral_nodes(nx, ny)
    return create_mesh(comm, cells, x, "triangle")


def half_annulus_nodes(nx: int = 41, ny: int = 17, inner=(1.0, 0.5), outer=(2.0, 1.5)):
    """TFI grid between two half ellipses (clockwise-oriented cells: s runs along the arcs)."""
    def arc(a, b):
        return _curve(lambda s: a * np.cos(np.pi * s), lambda s: b * np.sin(np.pi * s))

    return transfinite(
        arc(*inner), arc(*outer),
        _curve(lambda t: inner[0] + (outer[0] - inner[0]) * t, lambda t: 0 * t),
        _curve(lambda t: -inner[0] - (outer[0] - inner[0]) * t, lambda t: 0 * t),
        nx, ny,
    )


def half_annulus(nx: int = 41, ny: int = 17, comm: MPI.Comm = MPI.COMM_WORLD):
    """A valid TFI quadrilateral grid of an elliptic half-annulus."""
    return create_mesh(comm, structured_quads(nx, ny), half_annulus_nodes(nx, ny), "quadrilateral")


# Builders by name for the command line: each takes the number of nodes per side.
BUILDERS = {
    "swan": lambda n=21: swan(n),
    "chevron": lambda n=20: chevron(n),
    "perturbed-square": lambda n=21: perturbed_square(n),
    "perturbed-triangles": lambda n=21: perturbed_square(n, "triangle"),
    "half-annulus": lambda n=41: half_annulus(n, max(3, (n + 1) // 2 - 3)),
}
