"""Test grids: the paper's six grids (Section 7; docs/method.md section 6) and reference meshes.

Single-block TFI grids (swan, chevron, horseshoe, half-annulus) are the closed-form Coons
patch of the boundary curves; the multi-block engine is a gmsh transfinite mesh; the
Delaunay grids come from Shewchuk's Triangle. Every builder takes a resolution and an
element order: degree-2 TFI nodes are the patch on the finer grid (curved cells), degree-2
triangles are straight-sided, and gmsh places the engine's mid-edge nodes on its curves.
"""

import importlib.resources
from collections.abc import Callable

import numpy as np
from mpi4py import MPI

from ufl_smooth.meshes import (
    create_mesh,
    elevate_cells,
    elevate_triangles,
    fold_vertices,
    kuhn_tetrahedra,
    split_quads,
    structured_hexes,
    structured_quads,
    transfinite,
    with_planar_geometry,
)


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


def _tfi_mesh(nodes, nx: int, ny: int, order: int, comm: MPI.Comm):
    """A quadrilateral mesh of nx x ny corners from ``nodes(mx, my)`` on the order-p grid."""
    x = nodes(order * (nx - 1) + 1, order * (ny - 1) + 1)
    return create_mesh(comm, structured_quads(nx, ny, order), x, "quadrilateral", order)


def swan(n: int = 21, order: int = 1, comm: MPI.Comm = MPI.COMM_WORLD):
    """The swan TFI quadrilateral mesh, n x n corners."""
    return _tfi_mesh(lambda mx, my: swan_nodes(mx), n, n, order, comm)


def chevron(n: int = 20, order: int = 1, comm: MPI.Comm = MPI.COMM_WORLD):
    """The chevron TFI quadrilateral mesh, n x n corners (20 x 20 in the paper)."""
    return _tfi_mesh(lambda mx, my: chevron_nodes(mx), n, n, order, comm)


def _polyline(points) -> Callable:
    """The path through ``points`` parametrised by arc length on [0, 1]."""
    points = np.asarray(points, dtype=float)
    length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    length /= length[-1]
    return lambda u: np.stack(
        [np.interp(u, length, points[:, 0]), np.interp(u, length, points[:, 1])], axis=-1
    )


# The rectangular horseshoe: a U-shaped channel opening downwards (docs/method.md section 6).
HORSESHOE_INNER = [(-1.0, -2.0), (-1.0, 0.0), (1.0, 0.0), (1.0, -2.0)]
HORSESHOE_OUTER = [(-2.0, -2.0), (-2.0, 1.0), (2.0, 1.0), (2.0, -2.0)]


def horseshoe_nodes(nx: int, ny: int) -> np.ndarray:
    """TFI between the inner and outer paths, both uniform in arc length; nx along the U."""
    return transfinite(
        _polyline(HORSESHOE_INNER), _polyline(HORSESHOE_OUTER),
        _polyline([HORSESHOE_INNER[0], HORSESHOE_OUTER[0]]),
        _polyline([HORSESHOE_INNER[-1], HORSESHOE_OUTER[-1]]),
        nx, ny,
    )


def horseshoe(n: int = 11, order: int = 1, comm: MPI.Comm = MPI.COMM_WORLD):
    """The rectangular horseshoe TFI mesh: n corners across the channel, 5 (n - 1) + 1 along."""
    return _tfi_mesh(horseshoe_nodes, 5 * (n - 1) + 1, n, order, comm)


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
    order: int = 1, comm: MPI.Comm = MPI.COMM_WORLD,
):
    """A randomly perturbed grid of the unit square, quadrilaterals or right triangles.

    Only the corner nodes are perturbed: higher-order nodes stay at their straight places.
    """
    x = perturbed_square_nodes(n, amplitude, seed)
    cells = structured_quads(n, n)
    if cell == "triangle":
        cells, x = elevate_triangles(split_quads(cells), x, order)
    elif order > 1:
        cells = structured_quads(n, n, order)
        x = _elevate_grid(x, n, order)
    return create_mesh(comm, cells, x, cell, order)


def _elevate_grid(x: np.ndarray, n: int, order: int) -> np.ndarray:
    """Nodes of the order-p grid, bilinear in each cell of the n x n grid ``x``."""
    m = order * (n - 1) + 1
    grid = x.reshape(n, n, 2)
    u = np.arange(m) / order
    i = np.minimum(u.astype(int), n - 2)
    f = (u - i)[:, None]
    rows = grid[:, i] * (1 - f) + grid[:, i + 1] * f  # (n, m, 2): refined along x
    return (rows[i] * (1 - f[:, :, None]) + rows[i + 1] * f[:, :, None]).reshape(-1, 2)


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


def half_annulus(nx: int = 41, ny: int = 17, order: int = 1, comm: MPI.Comm = MPI.COMM_WORLD):
    """A valid TFI quadrilateral grid of an elliptic half-annulus (curved cells for order 2)."""
    return _tfi_mesh(half_annulus_nodes, nx, ny, order, comm)


# The engine: three valve chambers (squares with a circular hole each, O-grids), a domed head
# above them (convex) and a cylinder below the middle one (two re-entrant corners).
ENGINE_HOLE_RADII = (0.45, 0.3, 0.45)


def _engine_head(x):
    """Height of the domed cylinder head over the chambers' top edge y = 2."""
    return 2.5 + 0.5 * np.sin(np.pi * np.asarray(x) / 6.0)


def _engine_blocks(gmsh, n: int) -> None:
    """The engine's 16 transfinite blocks in the current gmsh model (geo kernel)."""
    geo = gmsh.model.geo
    points, lines = {}, {}

    def point(x, y):
        key = (round(x, 12), round(y, 12))
        if key not in points:
            points[key] = geo.addPoint(x, y, 0.0)
        return points[key]

    def line(a, b, nodes, curve=None):
        """Curve from point a to b, made once and reused reversed; ``curve`` makes it."""
        if (b, a) in lines:
            return -lines[(b, a)]
        if (a, b) not in lines:
            lines[(a, b)] = curve() if curve else geo.addLine(a, b)
            geo.mesh.setTransfiniteCurve(lines[(a, b)], nodes)
        return lines[(a, b)]

    def block(loop):
        surface = geo.addPlaneSurface([geo.addCurveLoop(loop)])
        geo.mesh.setTransfiniteSurface(surface)
        geo.mesh.setRecombine(2, surface)

    for c, radius in enumerate(ENGINE_HOLE_RADII):
        x0, centre = 2.0 * c, point(2.0 * c + 1.0, 1.0)
        corners = [point(x0 + dx, dy) for dx, dy in [(0, 0), (2, 0), (2, 2), (0, 2)]]
        on_circle = [
            point(x0 + 1.0 + radius * np.cos(a), 1.0 + radius * np.sin(a))
            for a in np.pi / 4 * np.array([5, 7, 1, 3])
        ]
        for k in range(4):
            a, b = corners[k], corners[(k + 1) % 4]
            p, q = on_circle[k], on_circle[(k + 1) % 4]
            arc = line(p, q, n, lambda p=p, q=q, o=centre: geo.addCircleArc(p, o, q))
            block([line(a, b, n), line(b, q, n), -arc, line(p, a, n)])
        top = [point(x0 + t, _engine_head(x0 + t)) for t in np.linspace(0.0, 2.0, 9)]
        dome = line(top[-1], top[0], n, lambda top=top: geo.addSpline(top[::-1]))
        block([line(corners[3], corners[2], n), line(corners[2], top[-1], n // 2 + 1), dome,
               line(top[0], corners[3], n // 2 + 1)])
    below = [point(2.0, -1.5), point(4.0, -1.5)]
    block([line(below[0], below[1], n), line(below[1], point(4.0, 0.0), n),
           line(point(4.0, 0.0), point(2.0, 0.0), n), line(point(2.0, 0.0), below[0], n)])


def _gmsh_mesh(name: str, geometry, cell: str, order: int, comm: MPI.Comm):
    """Mesh of the gmsh model that ``geometry(gmsh)`` builds (geo kernel) on rank 0."""
    x = cells = None
    if comm.rank == 0:
        from ufl_smooth.io import gmsh_session, model_arrays

        with gmsh_session() as gmsh:
            gmsh.model.add(name)
            geometry(gmsh)
            gmsh.model.geo.synchronize()
            gmsh.model.mesh.generate(2)
            gmsh.model.mesh.setOrder(order)
            _, x, cells, _, _ = model_arrays(gmsh)
    return create_mesh(comm, cells, x, cell, order)


def engine(n: int = 40, order: int = 1, comm: MPI.Comm = MPI.COMM_WORLD):
    """The engine-like multi-block TFI mesh; n nodes per block side (14.5 n^2 nodes in all)."""
    return _gmsh_mesh("engine", lambda gmsh: _engine_blocks(gmsh, n), "quadrilateral", order,
                      comm)


def _annulus_geometry(gmsh, n: int, cell: str, inner: float) -> None:
    """Two circles, radii ``inner`` and 1; quads as a 4-block transfinite O-grid."""
    geo = gmsh.model.geo
    centre = geo.addPoint(0.0, 0.0, 0.0)
    angles = np.pi / 2 * np.arange(4)
    rings = [[geo.addPoint(r * np.cos(a), r * np.sin(a), 0.0) for a in angles]
             for r in (inner, 1.0)]
    arcs = [[geo.addCircleArc(p[k], centre, p[(k + 1) % 4]) for k in range(4)] for p in rings]
    around = int(np.ceil(np.pi / 2 * (1 + inner) / 2 / ((1 - inner) / n)))
    if cell == "quadrilateral":
        spokes = [geo.addLine(rings[0][k], rings[1][k]) for k in range(4)]
        for k in range(4):
            loop = [arcs[0][k], spokes[(k + 1) % 4], -arcs[1][k], -spokes[k]]
            surface = geo.addPlaneSurface([geo.addCurveLoop(loop)])
            geo.mesh.setTransfiniteSurface(surface)
            geo.mesh.setRecombine(2, surface)
        for spoke in spokes:
            geo.mesh.setTransfiniteCurve(spoke, n + 1)
    else:
        geo.addPlaneSurface([geo.addCurveLoop(arcs[1]), geo.addCurveLoop(arcs[0])])
    for arc in arcs[0] + arcs[1]:
        geo.mesh.setTransfiniteCurve(arc, around + 1)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeMax", (1 - inner) / n)


def annulus(
    n: int = 8, order: int = 2, cell: str = "triangle", inner: float = 0.5,
    comm: MPI.Comm = MPI.COMM_WORLD,
):
    """An annulus (radii ``inner`` and 1) meshed by gmsh, n cells across its width.

    Quadrilaterals are a structured O-grid (transfinite, 4 blocks); triangles are gmsh's
    unstructured mesh. gmsh places the degree-2 nodes of boundary edges on the circles.
    """
    return _gmsh_mesh("annulus", lambda gmsh: _annulus_geometry(gmsh, n, cell, inner), cell,
                      order, comm)


def _delaunay_mesh(triangulation: dict | None, order: int, comm: MPI.Comm):
    """A triangle mesh from Triangle's output on rank 0 (``None`` elsewhere)."""
    cells = x = None
    if comm.rank == 0:
        cells, x = elevate_triangles(triangulation["triangles"], triangulation["vertices"], order)
    return create_mesh(comm, cells, x, "triangle", order)


def random_delaunay(n: int = 100, order: int = 1, seed: int = 0, comm: MPI.Comm = MPI.COMM_WORLD):
    """Delaunay triangles of n seeded random points in the unit square (Triangle)."""
    import triangle

    points = np.random.default_rng(seed).uniform(0.0, 1.0, size=(n, 2))
    triangulation = triangle.triangulate({"vertices": points}) if comm.rank == 0 else None
    return _delaunay_mesh(triangulation, order, comm)


def read_poly(path) -> dict:
    """Vertices, segments and holes of a Triangle .poly file (1-based numbering)."""
    with open(path) as f:
        rows = [r for r in (line.split("#")[0].split() for line in f) if r]
    nv = int(rows[0][0])
    vertices = np.array(rows[1 : 1 + nv], dtype=float)[:, 1:3]
    ns = int(rows[1 + nv][0])
    segments = np.array(rows[2 + nv : 2 + nv + ns], dtype=np.int64)[:, 1:3] - 1
    nh = int(rows[2 + nv + ns][0])
    holes = np.array(rows[3 + nv + ns : 3 + nv + ns + nh], dtype=float)[:, 1:3]
    return {"vertices": vertices, "segments": segments, "holes": holes}


def _relocate(tri: dict, fraction: float, share: float, seed: int) -> dict:
    """Move a share of the interior vertices part of the way to a neighbour (Section 7).

    A move is kept only if every triangle round the vertex keeps its orientation, so the
    result is a valid but poorer mesh, as the paper's relocated Lake Superior grid.
    """
    x, cells = tri["vertices"].copy(), tri["triangles"]
    boundary = np.zeros(len(x), dtype=bool)
    boundary[tri["segments"].ravel()] = True
    rng = np.random.default_rng(seed)
    interior = np.flatnonzero(~boundary)
    chosen = rng.choice(interior, size=int(share * len(interior)), replace=False)

    def areas(c):
        p = x[cells[c]]
        u, v = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
        return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]

    for vertex in chosen:  # a one-off build step over a few dozen vertices
        around = np.flatnonzero(np.any(cells == vertex, axis=1))
        before, old = np.sign(areas(around)), x[vertex].copy()
        neighbour = rng.choice(np.setdiff1d(cells[around], [vertex]))
        x[vertex] = old + fraction * (x[neighbour] - old)
        if np.any(np.sign(areas(around)) != before):
            x[vertex] = old
    return {**tri, "vertices": x}


def lake_superior(
    n: int = 1, order: int = 1, seed: int = 0, comm: MPI.Comm = MPI.COMM_WORLD
):
    """Lake Superior (518-vertex outline, 6 islands) meshed by Triangle, then degraded.

    ``n`` refines: the maximum triangle area is the outline's bounding-box area / (400 n^2).
    """
    import triangle

    tri = None
    if comm.rank == 0:
        poly = read_poly(importlib.resources.files("ufl_smooth") / "data" / "lake_superior.poly")
        box = np.ptp(poly["vertices"], axis=0).prod()
        tri = triangle.triangulate(poly, f"pq30a{box / (400 * n * n):.8f}")
        tri = _relocate(tri, fraction=0.7, share=0.05, seed=seed)
    return _delaunay_mesh(tri, order, comm)


# The paper's six grids (Section 7) in Table 1's order, with their default resolution.
PAPER_GRIDS = {
    "horseshoe": horseshoe,
    "chevron": chevron,
    "swan": swan,
    "random-delaunay": random_delaunay,
    "lake-superior": lake_superior,
    "engine": engine,
}

def unit_cube_nodes(n: int) -> np.ndarray:
    """Nodes of a uniform n^3 grid on the unit cube, node i + n j + n^2 k at (i, j, k) / (n - 1)."""
    s = np.linspace(0.0, 1.0, n)
    Z, Y, X = np.meshgrid(s, s, s, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)


def _box_mesh(x: np.ndarray, n: int, cell: str, order: int, comm: MPI.Comm, folds: int = 0):
    """Hexahedra or Kuhn tetrahedra on the n^3 corner nodes ``x``.

    Order-2 nodes are placed by each cell's trilinear (hexahedra) or affine (tetrahedra) map,
    after ``folds`` interior vertices were pushed across a neighbour
    (:func:`~ufl_smooth.meshes.fold_vertices`).
    """
    cells_of = structured_hexes if cell == "hexahedron" else kuhn_tetrahedra
    cells = cells_of(n)
    if folds:
        x = fold_vertices(x, cells, cell, folds)
    if order > 1:
        fine = cells_of(n, order)
        x = elevate_cells(cells, x, cell, order, fine, (order * (n - 1) + 1) ** 3)
        cells = fine
    return create_mesh(comm, cells, x, cell, order)


def perturbed_cube(
    n: int = 9, cell: str = "hexahedron", amplitude: float = 0.3, seed: int = 0,
    order: int = 1, comm: MPI.Comm = MPI.COMM_WORLD, folds: int = 0,
):
    """A randomly perturbed grid of the unit cube, hexahedra or Kuhn tetrahedra (six a cube).

    Interior corner nodes move at random by up to ``amplitude`` of the spacing per coordinate;
    higher-order nodes follow their cell's degree-1 map. ``folds`` vertices are then pushed
    across a neighbour.
    """
    x = unit_cube_nodes(n)
    rng = np.random.default_rng(seed)
    interior = np.all((x > 1e-12) & (x < 1 - 1e-12), axis=1)
    x[interior] += amplitude / (n - 1) * rng.uniform(-1, 1, size=(interior.sum(), 3))
    return _box_mesh(x, n, cell, order, comm, folds)


def uniform_cube(n: int = 5, cell: str = "hexahedron", order: int = 1,
                 comm: MPI.Comm = MPI.COMM_WORLD):
    """A uniform grid of the unit cube, hexahedra or Kuhn tetrahedra."""
    return perturbed_cube(n, cell, amplitude=0.0, order=order, comm=comm)


def curved_duct_nodes(n: int = 11, nz: int = 6) -> np.ndarray:
    """A hexahedral TFI of a curved duct whose sections turn from the square into the swan.

    The section at height z is the TFI of the swan's boundary curves with their bulges scaled
    by a = sin(pi z) (the unit square at both ends, the swan, folded for n >= 11, half way),
    shifted by x + 0.2 a. The end faces and the side walls are valid; the folds are inside.
    n x n x nz nodes, node i + n j + n^2 k.
    """
    layers = []
    for z in np.linspace(0.0, 1.0, nz):
        section = _duct_section(np.sin(np.pi * z), n)
        layers.append(np.column_stack([section, np.full(len(section), z)]))
    return np.concatenate(layers)


def _duct_section(a: float, n: int) -> np.ndarray:
    """The swan TFI with its bulges scaled by a and shifted by 0.2 a along x."""
    return transfinite(
        _curve(lambda s: s + 0.2 * a, lambda s: 0 * s),
        _curve(lambda s: s + 0.2 * a, lambda s: 1 - a * (3 * s - 3 * s**2)),
        _curve(lambda t: 0 * t + 0.2 * a, lambda t: t),
        _curve(lambda t: 1 + a * (2 * t - 2 * t**2) + 0.2 * a, lambda t: t),
        n, n,
    )


def curved_duct(n: int = 11, order: int = 1, nz: int | None = None,
                comm: MPI.Comm = MPI.COMM_WORLD):
    """The curved duct (a 3D swan): hexahedra of n x n x nz corners (nz = n by default).

    Order 2 takes the TFI's nodes on the finer grid (curved cells).
    """
    nz = n if nz is None else nz
    m, mz = order * (n - 1) + 1, order * (nz - 1) + 1
    return create_mesh(comm, structured_hexes(n, order, nz), curved_duct_nodes(m, mz),
                       "hexahedron", order)


def solid_with_hole(h: float = 0.25, order: int = 1, folds: int = 0,
                    comm: MPI.Comm = MPI.COMM_WORLD):
    """A gmsh tetrahedral mesh of a block [0, 2] x [0, 1] x [0, 1] with a cylindrical hole.

    The hole (radius 0.25, axis z through (1, 0.5)) is cut by OpenCASCADE's boolean
    difference; mesh size ``h``. Order 2 has gmsh's curved nodes on the hole. ``folds``
    interior vertices are pushed across a neighbour (order 1 only).
    """
    x = cells = None
    if comm.rank == 0:
        from ufl_smooth.io import gmsh_session, model_arrays

        with gmsh_session() as gmsh:
            gmsh.model.add("solid-with-hole")
            occ = gmsh.model.occ
            box = occ.addBox(0, 0, 0, 2, 1, 1)
            hole = occ.addCylinder(1, 0.5, 0, 0, 0, 1, 0.25)
            occ.cut([(3, box)], [(3, hole)])
            occ.synchronize()
            gmsh.option.setNumber("Mesh.MeshSizeMax", h)
            gmsh.option.setNumber("Mesh.MeshSizeMin", h)
            gmsh.model.mesh.generate(3)
            gmsh.model.mesh.setOrder(order)
            _, x, cells, _, _ = model_arrays(gmsh)
        if folds:
            if order > 1:
                raise ValueError("folds are made on order-1 meshes only")
            x = fold_vertices(x, cells, "tetrahedron", folds)
    return create_mesh(comm, cells, x, "tetrahedron", order)


# Builders by name for the command line: each takes a resolution n and an element order.
BUILDERS = {
    **PAPER_GRIDS,
    "perturbed-square": lambda n=21, order=1: perturbed_square(n, order=order),
    "perturbed-triangles": lambda n=21, order=1: perturbed_square(n, "triangle", order=order),
    "half-annulus": lambda n=41, order=1: half_annulus(n, max(3, (n + 1) // 2 - 3), order),
    "annulus": lambda n=8, order=1: annulus(n, order),
    "annulus-quads": lambda n=8, order=1: annulus(n, order, "quadrilateral"),
    "perturbed-cube": lambda n=9, order=1: perturbed_cube(n, order=order),
    "perturbed-tetrahedra": lambda n=9, order=1: perturbed_cube(n, "tetrahedron", order=order),
    "curved-duct": lambda n=11, order=1: curved_duct(n, order),
    "solid-with-hole": lambda n=8, order=1: solid_with_hole(2.0 / n, order),
}


def bunched_square(n: int = 9, cell: str = "triangle", comm: MPI.Comm = MPI.COMM_WORLD):
    """The unit square's uniform n x n-node grid under x -> x^(1 + 1.5 y).

    The walls stay; the top wall's nodes are bunched at x = 0, the bottom wall's stay
    uniform (a test of sliding boundary nodes).
    """
    mesh = uniform_square(n, cell, comm=comm)
    x = mesh.geometry.x[:, :2].copy()
    x[:, 0] = x[:, 0] ** (1 + 1.5 * x[:, 1])
    return with_planar_geometry(mesh, x)


def bunched_annulus(n: int = 6, order: int = 1, comm: MPI.Comm = MPI.COMM_WORLD):
    """The annulus of :func:`annulus` (triangles) under theta -> theta + 0.6 sin(theta).

    On both circles the nodes are bunched at theta = pi and spread at theta = 0; the order-2
    nodes stay on the circles (a test of sliding boundary nodes).
    """
    mesh = annulus(n, order, "triangle", comm=comm)
    x = mesh.geometry.x[:, :2]
    r, theta = np.hypot(x[:, 0], x[:, 1]), np.arctan2(x[:, 1], x[:, 0])
    theta = theta + 0.6 * np.sin(theta)
    return with_planar_geometry(mesh, np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1))


# The 3D gmsh corpus (ufl_smooth.corpus3d) for the command line: each case and its folded
# variant, written from gmsh's own .msh file, so that the physical groups come along.
def _corpus_3d() -> dict[str, tuple[str, bool]]:
    """Gallery name -> (corpus3d case, folded)."""
    from ufl_smooth import corpus3d

    names = {name: (name, False) for name in corpus3d.CASES}
    return names | {f"{name}-folded": (name, True) for name in corpus3d.CASES
                    if name not in corpus3d.UNFOLDABLE}


CORPUS_3D = _corpus_3d()


def write_corpus_case(name: str, output, comm: MPI.Comm = MPI.COMM_WORLD) -> None:
    """Write the 3D corpus case ``name`` (a key of :data:`CORPUS_3D`) to ``output`` (collective).

    .msh is gmsh's file itself (its physical groups included); .xdmf and .bp are written from
    it with the groups as cell and facet tags.
    """
    import pathlib
    import shutil
    import tempfile

    from ufl_smooth import corpus3d
    from ufl_smooth.io import atomic_path, on_rank_zero, read_mesh, write_mesh

    case, folded = CORPUS_3D[name]
    output = pathlib.Path(output)
    folder = comm.bcast(tempfile.mkdtemp(prefix=".ufl-smooth-gallery-", dir=output.parent)
                        if comm.rank == 0 else None)
    try:
        records = (corpus3d.build_pair(case, folder, comm) if folded
                   else (corpus3d.build(case, folder, comm=comm),))
        path = records[-1].path
        if output.suffix == ".msh":
            def copy() -> None:
                with atomic_path(output) as tmp:
                    shutil.copyfile(path, tmp)

            on_rank_zero(comm, copy)
        else:
            source = read_mesh(path, comm)
            write_mesh(source, source.mesh, output)
    finally:
        comm.barrier()
        if comm.rank == 0:
            shutil.rmtree(folder, ignore_errors=True)
