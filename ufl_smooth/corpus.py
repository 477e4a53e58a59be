"""A corpus of real gmsh meshes, clean and folded, that the smoother was not designed for.

Every case is a gmsh model (geo or OpenCASCADE kernel) meshed by one of gmsh's own
algorithms and written as a .msh 4.1 file with physical groups: a surface group ``domain``
and curve groups for the boundary (``inlet``, ``outlet``, ``walls``, ``hole``, ...). Each
clean case has a folded variant: a few interior vertices, two cell layers away from the
boundary, are pushed across the line through their two neighbours in one adjacent cell, to
half their distance from it on the far side, so that cell inverts (for order 2, the mid-edge
nodes of the moved vertex's edges follow it); boundary nodes are untouched. The
boundary-motion cases (``MOTIONS``) instead move the nodes of a hole's boundary (rotated or
shifted) and leave the interior nodes where they were.

A cell counts as inverted where det J, at its nodes and Gauss points, has the sign
opposite to its surface's total area, or is zero (the test of
:func:`ufl_smooth.quality.count_inverted`); this count works on mixed meshes too. Meshes are
built on rank 0 and the records broadcast, so every rank gets the same list.

Usage::

    from ufl_smooth import corpus
    records = corpus.build_all(folder)                 # every case, clean and folded
    clean, folded = corpus.build_pair("dfg-quads", folder, h=0.05)
    moved = corpus.build("ellipse-quads-rotate90", folder)
"""

import dataclasses
import pathlib
from collections.abc import Callable

import numpy as np
from mpi4py import MPI

from ufl_smooth.io import gmsh_session

# gmsh element type -> (cell name, degree, number of corners)
_ELEMENTS = {2: ("triangle", 1, 3), 3: ("quadrilateral", 1, 4), 9: ("triangle", 2, 3),
             10: ("quadrilateral", 2, 4)}
_FOLD_COUNT = 4
_FOLD_DEPTH = 0.5  # how far past the line a folded vertex goes, relative to its distance
_FOLD_SEED = 2024

DFG = {"length": 2.2, "height": 0.41, "centre": (0.2, 0.2), "radius": 0.05}


@dataclasses.dataclass
class CorpusMesh:
    """One corpus mesh file and what it contains.

    Attributes:
        name: case name (a key of ``CASES`` or ``MOTIONS``, with ``-folded`` for a fold).
        path: the .msh file.
        cell_types: cell names present, e.g. ``("triangle", "quadrilateral")``.
        order: geometric degree of the cells (1 or 2).
        mixed: both triangles and quadrilaterals (the project's reader refuses these).
        folded: the nodes were moved on purpose so that cells invert.
        notes: what the case is, and what is unusual about it.
        cells: number of 2D cells.
        nodes: number of nodes of 2D cells.
        inverted: cells whose Jacobian determinant is <= 0 (wrong sign) somewhere.
        moved: gmsh tags of the nodes moved from the clean mesh (folded cases).
        meta: geometry facts for checks: ``circle`` (cx, cy, r) of a curved hole,
            ``motion`` (kind, centre, angle or shift) for the boundary-motion cases.
    """

    name: str
    path: pathlib.Path
    cell_types: tuple[str, ...]
    order: int
    mixed: bool
    folded: bool
    notes: str
    cells: int = 0
    nodes: int = 0
    inverted: int = 0
    moved: tuple[int, ...] = ()
    meta: dict = dataclasses.field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# Geometry helpers


def _options(gmsh, **values) -> None:
    """Set ``Mesh.<name>`` options."""
    for key, value in values.items():
        gmsh.option.setNumber(f"Mesh.{key}", value)


def _size_from_fields_only(gmsh) -> None:
    """Let a background field alone set the size (not points, curvature or boundary)."""
    _options(gmsh, MeshSizeExtendFromBoundary=0, MeshSizeFromPoints=0, MeshSizeFromCurvature=0)


def _threshold(gmsh, curves=(), points=(), size_min=0.01, size_max=0.1, dist_min=0.0,
               dist_max=0.3) -> int:
    """A Distance + Threshold size field near the given curves and points; returns its tag."""
    field = gmsh.model.mesh.field
    distance = field.add("Distance")
    if curves:
        field.setNumbers(distance, "CurvesList", list(curves))
        field.setNumber(distance, "Sampling", 200)
    if points:
        field.setNumbers(distance, "PointsList", list(points))
    threshold = field.add("Threshold")
    field.setNumber(threshold, "InField", distance)
    field.setNumber(threshold, "SizeMin", size_min)
    field.setNumber(threshold, "SizeMax", size_max)
    field.setNumber(threshold, "DistMin", dist_min)
    field.setNumber(threshold, "DistMax", dist_max)
    return threshold


def _background(gmsh, *fields: int) -> None:
    """Use the minimum of the fields as the mesh size."""
    field = gmsh.model.mesh.field
    if len(fields) == 1:
        field.setAsBackgroundMesh(fields[0])
        return
    minimum = field.add("Min")
    field.setNumbers(minimum, "FieldsList", list(fields))
    field.setAsBackgroundMesh(minimum)


def _physical_groups(gmsh, namer: Callable | None = None) -> None:
    """A surface group ``domain`` and curve groups for the boundary of the union of surfaces.

    ``namer(box, domain_box)`` names a boundary curve from its bounding box and the domain's
    (each ``(xmin, ymin, xmax, ymax)``); by default the channel names: ``inlet`` (x = xmin),
    ``outlet`` (x = xmax), ``walls`` (y = ymin or ymax) and ``hole`` (everything else).
    """
    surfaces = [tag for _, tag in gmsh.model.getEntities(2)]
    boxes = np.array([gmsh.model.getBoundingBox(2, s) for s in surfaces])
    domain_box = (boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 3].max(), boxes[:, 4].max())
    namer = namer or _channel_names
    groups: dict[str, list[int]] = {}
    boundary = gmsh.model.getBoundary([(2, s) for s in surfaces], combined=True, oriented=False)
    for _, curve in boundary:
        xmin, ymin, _, xmax, ymax, _ = gmsh.model.getBoundingBox(1, abs(curve))
        groups.setdefault(namer((xmin, ymin, xmax, ymax), domain_box), []).append(abs(curve))
    gmsh.model.setPhysicalName(2, gmsh.model.addPhysicalGroup(2, surfaces, 1), "domain")
    for k, (name, curves) in enumerate(sorted(groups.items())):
        gmsh.model.setPhysicalName(1, gmsh.model.addPhysicalGroup(1, curves, 10 + k), name)


def _channel_names(box, domain_box, tol: float = 1e-5,
                   labels=("inlet", "outlet", "walls", "walls", "hole")) -> str:
    """Inlet, outlet, walls or hole, by where a boundary curve's bounding box lies.

    ``labels`` name the curves on x = xmin, x = xmax, y = ymin, y = ymax and the others.
    OpenCASCADE pads bounding boxes by its tolerance (about 1e-7), hence ``tol``.
    """
    xmin, ymin, xmax, ymax = box
    dxmin, dymin, dxmax, dymax = domain_box
    on_side = [abs(xmax - dxmin) < tol, abs(xmin - dxmax) < tol, abs(ymax - dymin) < tol,
               abs(ymin - dymax) < tol, True]
    return labels[on_side.index(True)]


def _plate_names(box, domain_box) -> str:
    """Left, right, bottom, top or hole, by where a boundary curve's bounding box lies."""
    return _channel_names(box, domain_box, labels=("left", "right", "bottom", "top", "hole"))


def _walls_only(box, domain_box) -> str:
    """Every boundary curve is a wall (the TFI shapes have no inlet or hole)."""
    return "walls"


def _channel(gmsh, length: float, height: float) -> int:
    """The channel rectangle (OpenCASCADE) as a surface tag."""
    return gmsh.model.occ.addRectangle(0.0, 0.0, 0.0, length, height)


def _cut(gmsh, outer: int, holes: list[int]) -> list[int]:
    """Surfaces of ``outer`` minus ``holes`` (OpenCASCADE), synchronised."""
    out, _ = gmsh.model.occ.cut([(2, outer)], [(2, h) for h in holes])
    gmsh.model.occ.synchronize()
    return [tag for _, tag in out]


def _curves_near(gmsh, centre, radius: float, tol: float = 1e-6) -> list[int]:
    """Curves whose bounding box lies within the circle's box (a hole's boundary)."""
    cx, cy = centre
    return [
        tag for _, tag in gmsh.model.getEntities(1)
        if all(abs(v - c) <= radius + tol for v, c in zip(
            np.take(gmsh.model.getBoundingBox(1, tag), [0, 1, 3, 4]), (cx, cy, cx, cy),
            strict=True))
    ]


def _dfg_geometry(gmsh, hole: Callable | None = None) -> list[int]:
    """The DFG channel (2.2 x 0.41) minus a hole (the DFG cylinder by default)."""
    cx, cy = DFG["centre"]
    disk = hole(gmsh) if hole else gmsh.model.occ.addDisk(cx, cy, 0.0, DFG["radius"],
                                                          DFG["radius"])
    return _cut(gmsh, _channel(gmsh, DFG["length"], DFG["height"]), [disk])


# ---------------------------------------------------------------------------------------------
# The cases: each builds, meshes and labels the current gmsh model; returns its meta dict.


def plate_two_holes(gmsh, h: float = 0.06) -> dict:
    """Frontal triangles (Mesh.Algorithm 6) of a 2 x 1 plate with two circular holes."""
    holes = [(0.55, 0.5, 0.2), (1.4, 0.45, 0.25)]
    disks = [gmsh.model.occ.addDisk(x, y, 0.0, r, r) for x, y, r in holes]
    _cut(gmsh, gmsh.model.occ.addRectangle(0.0, 0.0, 0.0, 2.0, 1.0), disks)
    _options(gmsh, Algorithm=6, MeshSizeMax=h, MeshSizeMin=h / 2)
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh, _plate_names)
    return {"circle": holes[0]}


def split_rectangle_delaunay(gmsh, h: float = 0.08) -> dict:
    """Delaunay triangles (Algorithm 5) of a rectangle split by a spline into two surfaces.

    The rectangle [0, 2] x [0, 1] has a hole (radius 0.12 at (0.5, 0.5)) and is fragmented
    by an S-shaped spline from the bottom to the top edge; a Distance + Threshold field
    refines near the hole and near a point (1.6, 0.3) of the right surface.
    """
    occ = gmsh.model.occ
    rectangle = occ.addRectangle(0.0, 0.0, 0.0, 2.0, 1.0)
    disk = occ.addDisk(0.5, 0.5, 0.0, 0.12, 0.12)
    (plate,), _ = occ.cut([(2, rectangle)], [(2, disk)])
    spline = occ.addSpline([occ.addPoint(x, y, 0.0) for x, y in
                            [(1.0, 0.0), (1.15, 0.3), (0.85, 0.7), (1.0, 1.0)]])
    spot = occ.addPoint(1.6, 0.3, 0.0)
    occ.fragment([plate], [(1, spline), (0, spot)])
    occ.synchronize()
    hole = _curves_near(gmsh, (0.5, 0.5), 0.12)
    near_hole = _threshold(gmsh, curves=hole, size_min=h / 4, size_max=h, dist_min=0.02,
                           dist_max=0.4)
    near_spot = _threshold(gmsh, points=[spot], size_min=h / 5, size_max=h, dist_min=0.01,
                           dist_max=0.3)
    _background(gmsh, near_hole, near_spot)
    _size_from_fields_only(gmsh)
    _options(gmsh, Algorithm=5)
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh, _plate_names)
    return {"circle": (0.5, 0.5, 0.12)}


def _dfg_refined(gmsh, h: float, factor: float = 4.0) -> None:
    """A Threshold field refining the DFG channel near its hole to h / factor."""
    hole = _curves_near(gmsh, DFG["centre"], 0.1)
    _background(gmsh, _threshold(gmsh, curves=hole, size_min=h / factor, size_max=h,
                                 dist_min=0.01, dist_max=0.3))
    _size_from_fields_only(gmsh)


def dfg_quads(gmsh, h: float = 0.03, order: int = 1) -> dict:
    """The DFG channel recombined by Frontal-Delaunay for quads (Algorithm 8), all quads.

    Mesh.RecombineAll = 1 with Algorithm 8 and the blossom full-quad recombination
    (RecombinationAlgorithm 3), refined near the cylinder by a Threshold field.
    """
    _dfg_geometry(gmsh)
    _dfg_refined(gmsh, h)
    _options(gmsh, Algorithm=8, RecombineAll=1, RecombinationAlgorithm=3)
    gmsh.model.mesh.generate(2)
    gmsh.model.mesh.setOrder(order)
    _physical_groups(gmsh)
    return {"circle": (*DFG["centre"], DFG["radius"])}


def dfg_mixed(gmsh, h: float = 0.03) -> dict:
    """The DFG channel, Frontal-Delaunay (Algorithm 6) recombined by simple recombination.

    Mesh.RecombineAll = 1 with the simple (not blossom) recombination, RecombinationAlgorithm
    0, leaves triangles where no pair merges well: a mixed mesh.
    """
    _dfg_geometry(gmsh)
    _dfg_refined(gmsh, h)
    _options(gmsh, Algorithm=6, RecombineAll=1, RecombinationAlgorithm=0)
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh)
    return {"circle": (*DFG["centre"], DFG["radius"])}


def dfg_triangles(gmsh, h: float = 0.04) -> dict:
    """The DFG channel in frontal triangles (Algorithm 6), refined near the cylinder."""
    _dfg_geometry(gmsh)
    _dfg_refined(gmsh, h)
    _options(gmsh, Algorithm=6)
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh)
    return {"circle": (*DFG["centre"], DFG["radius"])}


def blossom_hole(gmsh, h: float = 0.07) -> dict:
    """Blossom recombination (RecombinationAlgorithm 1) of a trapezoid with a square hole.

    The trapezoid (0, 0), (2, 0), (1.6, 1.2), (0.3, 1.2) has a square hole of side 0.4
    turned by 30 degrees; triangles by Delaunay (Algorithm 5), then blossom (as gmsh gives:
    usually a few triangles stay).
    """
    occ = gmsh.model.occ
    corners = [(0.0, 0.0), (2.0, 0.0), (1.6, 1.2), (0.3, 1.2)]
    points = [occ.addPoint(x, y, 0.0) for x, y in corners]
    lines = [occ.addLine(points[k], points[(k + 1) % 4]) for k in range(4)]
    plate = occ.addPlaneSurface([occ.addCurveLoop(lines)])
    square = occ.addRectangle(-0.2, -0.2, 0.0, 0.4, 0.4)
    occ.rotate([(2, square)], 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, np.pi / 6)
    occ.translate([(2, square)], 0.95, 0.55, 0.0)
    _cut(gmsh, plate, [square])

    def names(box, domain_box):
        return "bottom" if abs(box[3] - domain_box[1]) < 1e-5 else (
            "hole" if box[0] > 0.5 and box[2] < 1.4 and box[1] > 0.1 else "walls")

    _options(gmsh, Algorithm=5, RecombineAll=1, RecombinationAlgorithm=1, MeshSizeMax=h)
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh, names)
    return {}


def _two_blocks(gmsh, n: int, right_quads: bool) -> None:
    """A transfinite square [0, 1]^2 beside an unstructured block [1, 2.2] x [0, 1] with a hole.

    geo kernel; the shared curve x = 1 is transfinite with n nodes for both blocks.
    """
    geo = gmsh.model.geo
    h = 1.0 / (n - 1)
    p = [geo.addPoint(x, y, 0.0, h) for x, y in
         [(0, 0), (1, 0), (2.2, 0), (2.2, 1), (1, 1), (0, 1)]]
    bottom_l, bottom_r = geo.addLine(p[0], p[1]), geo.addLine(p[1], p[2])
    right, top_r = geo.addLine(p[2], p[3]), geo.addLine(p[3], p[4])
    top_l, left = geo.addLine(p[4], p[5]), geo.addLine(p[5], p[0])
    middle = geo.addLine(p[1], p[4])
    centre = geo.addPoint(1.6, 0.5, 0.0, h)
    r = 0.2
    ring = [geo.addPoint(1.6 + r * np.cos(a), 0.5 + r * np.sin(a), 0.0, h / 2)
            for a in np.pi / 2 * np.arange(4)]
    arcs = [geo.addCircleArc(ring[k], centre, ring[(k + 1) % 4]) for k in range(4)]
    block = geo.addPlaneSurface([geo.addCurveLoop([bottom_l, middle, top_l, left])])
    free = geo.addPlaneSurface([geo.addCurveLoop([bottom_r, right, top_r, -middle]),
                                geo.addCurveLoop(arcs)])
    for curve in (bottom_l, middle, top_l, left):
        geo.mesh.setTransfiniteCurve(curve, n)
    geo.mesh.setTransfiniteSurface(block)
    geo.mesh.setRecombine(2, block)
    if right_quads:
        geo.mesh.setRecombine(2, free)
    geo.remove([(0, centre)])
    geo.synchronize()


def tfi_unstructured_mixed(gmsh, n: int = 21) -> dict:
    """A transfinite quad block next to an unstructured triangle block with a hole (mixed)."""
    _two_blocks(gmsh, n, right_quads=False)
    _options(gmsh, Algorithm=6)
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh, _plate_names)
    return {"circle": (1.6, 0.5, 0.2)}


def tfi_unstructured_quads(gmsh, n: int = 21) -> dict:
    """The same two blocks, both recombined (Algorithm 8 + blossom full-quad): all quads."""
    _two_blocks(gmsh, n, right_quads=True)
    _options(gmsh, Algorithm=8, RecombinationAlgorithm=3)
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh, _plate_names)
    return {"circle": (1.6, 0.5, 0.2)}


def _cylinder_layer(gmsh, h: float, quads: int) -> None:
    """The DFG channel with a BoundaryLayer field round its cylinder."""
    _dfg_geometry(gmsh)
    hole = _curves_near(gmsh, DFG["centre"], 0.1)
    field = gmsh.model.mesh.field
    layer = field.add("BoundaryLayer")
    field.setNumbers(layer, "CurvesList", hole)
    field.setNumber(layer, "Size", 0.002)
    field.setNumber(layer, "Ratio", 1.3)
    field.setNumber(layer, "Thickness", 0.015)
    field.setNumber(layer, "Quads", quads)
    field.setAsBoundaryLayer(layer)
    _dfg_refined(gmsh, h, factor=3.0)
    _options(gmsh, Algorithm=6)
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh)


def boundary_layer(gmsh, h: float = 0.04) -> dict:
    """A quad boundary layer (BoundaryLayer field, Quads = 1) round the DFG cylinder.

    Thin layer cells (first height 0.002, ratio 1.3, thickness 0.015) in triangles outside.
    """
    _cylinder_layer(gmsh, h, quads=1)
    return {"circle": (*DFG["centre"], DFG["radius"])}


def boundary_layer_triangles(gmsh, h: float = 0.04) -> dict:
    """The same boundary layer with its quads split (Quads = 0): all triangles."""
    _cylinder_layer(gmsh, h, quads=0)
    return {"circle": (*DFG["centre"], DFG["radius"])}


def _naca_layer(gmsh, h: float, quads: int, points: int = 40) -> None:
    """A NACA 0012 airfoil (chord 1, 5 degrees incidence) in a 4 x 2 box, boundary layer.

    geo kernel: two splines (upper and lower surface) meet at the leading edge and at the
    sharp trailing edge, where the layer fans out (FanPointsList).
    """
    geo = gmsh.model.geo
    beta = np.linspace(0.0, np.pi, points)
    x = (1 - np.cos(beta)) / 2  # cosine spacing: denser at both edges
    t = 0.6 * (0.2969 * np.sqrt(x) - 0.1260 * x - 0.3516 * x**2 + 0.2843 * x**3
               - 0.1036 * x**4)  # the closed-trailing-edge NACA 0012 thickness
    angle = np.radians(-5.0)

    def point(px, py, size):
        """A point of the airfoil turned about its quarter chord."""
        u, v = px - 0.25, py
        return geo.addPoint(np.cos(angle) * u - np.sin(angle) * v + 0.25,
                            np.sin(angle) * u + np.cos(angle) * v, 0.0, size)

    leading, trailing = point(0.0, 0.0, h / 15), point(1.0, 0.0, h / 6)
    upper = [point(px, py, h / 6) for px, py in zip(x[-2:0:-1], t[-2:0:-1], strict=True)]
    lower = [point(px, -py, h / 6) for px, py in zip(x[1:-1], t[1:-1], strict=True)]
    curves = [geo.addSpline([trailing, *upper, leading]),
              geo.addSpline([leading, *lower, trailing])]
    box = [geo.addPoint(bx, by, 0.0, h) for bx, by in [(-1, -1), (3, -1), (3, 1), (-1, 1)]]
    lines = [geo.addLine(box[k], box[(k + 1) % 4]) for k in range(4)]
    geo.addPlaneSurface([geo.addCurveLoop(lines), geo.addCurveLoop(curves)])
    geo.synchronize()
    field = gmsh.model.mesh.field
    layer = field.add("BoundaryLayer")
    field.setNumbers(layer, "CurvesList", curves)
    field.setNumbers(layer, "FanPointsList", [trailing])
    field.setNumber(layer, "Size", 0.002)
    field.setNumber(layer, "Ratio", 1.25)
    field.setNumber(layer, "Thickness", 0.02)
    field.setNumber(layer, "Quads", quads)
    field.setAsBoundaryLayer(layer)
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh, lambda box, domain: _channel_names(
        box, domain, labels=("inlet", "outlet", "walls", "walls", "airfoil")))


def airfoil_layer(gmsh, h: float = 0.25) -> dict:
    """A quad boundary layer (Quads = 1) round a NACA 0012 airfoil, triangles outside."""
    _naca_layer(gmsh, h, quads=1)
    return {}


def airfoil_layer_triangles(gmsh, h: float = 0.25) -> dict:
    """The airfoil's boundary layer with its quads split (Quads = 0): all triangles."""
    _naca_layer(gmsh, h, quads=0)
    return {}


def plate_hole_p2(gmsh, h: float = 0.08) -> dict:
    """Order-2 frontal triangles of a unit square with a hole of radius 0.25 at its centre.

    gmsh's setOrder(2) puts the mid-edge nodes of the hole's edges on the circle; it does
    not untangle the curved cells (Mesh.HighOrderOptimize = 0).
    """
    _cut(gmsh, gmsh.model.occ.addRectangle(0.0, 0.0, 0.0, 1.0, 1.0),
         [gmsh.model.occ.addDisk(0.5, 0.5, 0.0, 0.25, 0.25)])
    _options(gmsh, Algorithm=6, MeshSizeMax=h, MeshSizeMin=h / 2)
    gmsh.model.mesh.generate(2)
    gmsh.model.mesh.setOrder(2)
    _physical_groups(gmsh, _plate_names)
    return {"circle": (0.5, 0.5, 0.25)}


def dfg_quads_p2(gmsh, h: float = 0.04) -> dict:
    """The all-quad DFG channel at order 2 (9-node quads, curved on the cylinder)."""
    return dfg_quads(gmsh, h, order=2)


def t11_quads(gmsh, scale: float = 0.05) -> dict:
    """The gmsh tutorial t11's quad mesh: a square with a disc, recombined and subdivided.

    The square (-1.25, -0.5) - (1.25, 1.25) of t11 with its MathEval size field
    ``scale * (1 + 30 (y - x^2)^2 + (1 - x)^2)`` (t11 has scale 0.01), fragmented with a disc
    (radius 0.3 at (-0.6, 0.6)) into two surfaces; blossom recombination and the full-quad
    subdivision (Mesh.SubdivisionAlgorithm = 1) give all quads.
    """
    occ = gmsh.model.occ
    square = occ.addRectangle(-1.25, -0.5, 0.0, 2.5, 1.75)
    disc = occ.addDisk(-0.6, 0.6, 0.0, 0.3, 0.3)
    occ.fragment([(2, square)], [(2, disc)])
    occ.synchronize()
    field = gmsh.model.mesh.field
    size = field.add("MathEval")
    field.setString(size, "F", f"{scale}*(1.0+30.*(y-x*x)*(y-x*x) + (1-x)*(1-x))")
    field.setAsBackgroundMesh(size)
    _size_from_fields_only(gmsh)
    _options(gmsh, RecombineAll=1, SubdivisionAlgorithm=1)
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh, _walls_only)
    return {}


def _transfinite_block(geo, corners: list[int], sides: list[list[int]], counts) -> int:
    """A recombined transfinite surface bounded by ``sides`` (lists of curves, in order)."""
    for side, count in zip(sides, counts, strict=True):
        for curve, nodes in zip(side, count if isinstance(count, list) else [count],
                                strict=True):
            geo.mesh.setTransfiniteCurve(abs(curve), nodes)
    surface = geo.addPlaneSurface([geo.addCurveLoop([c for side in sides for c in side])])
    geo.mesh.setTransfiniteSurface(surface, cornerTags=corners)
    geo.mesh.setRecombine(2, surface)
    return surface


def l_tfi(gmsh, n: int = 11) -> dict:
    """An L-shaped TFI quad grid (3 blocks) with a 180-degree corner at the re-entrant corner.

    The L is [0, 2]^2 minus [1, 2]^2. The lower block [0, 2] x [0, 1] has its TFI corners at
    (0, 0), (2, 0), (2, 1) and the re-entrant corner (1, 1), where its boundary is straight:
    its one cell there has a 180-degree angle (det J = 0 at that corner, so it counts as
    inverted). The upper arm [0, 1] x [1, 2] is two blocks stacked.
    """
    geo = gmsh.model.geo
    p = {xy: geo.addPoint(*xy, 0.0) for xy in
         [(0, 0), (2, 0), (2, 1), (1, 1), (0, 1), (1, 1.5), (0, 1.5), (1, 2), (0, 2)]}

    def line(a, b):
        return geo.addLine(p[a], p[b])

    bottom, right, top_r = line((0, 0), (2, 0)), line((2, 0), (2, 1)), line((2, 1), (1, 1))
    shared, left = line((1, 1), (0, 1)), line((0, 1), (0, 0))
    mid_r, mid, mid_l = line((1, 1), (1, 1.5)), line((1, 1.5), (0, 1.5)), line((0, 1.5), (0, 1))
    top_arm_r, top, top_arm_l = line((1, 1.5), (1, 2)), line((1, 2), (0, 2)), line((0, 2),
                                                                                 (0, 1.5))
    m = (n - 1) // 2 + 1  # nodes on the half-height sides
    # Opposite sides of the lower block: bottom (2 n - 1 nodes) and top_r; right and the
    # bent side (shared + left).
    _transfinite_block(geo, [p[(0, 0)], p[(2, 0)], p[(2, 1)], p[(1, 1)]],
                       [[bottom], [right], [top_r], [shared, left]],
                       [2 * n - 1, 2 * n - 1, 2 * n - 1, [n, n]])
    _transfinite_block(geo, [p[(1, 1)], p[(1, 1.5)], p[(0, 1.5)], p[(0, 1)]],
                       [[mid_r], [mid], [mid_l], [-shared]], [m, n, m, n])
    _transfinite_block(geo, [p[(1, 1.5)], p[(1, 2)], p[(0, 2)], p[(0, 1.5)]],
                       [[top_arm_r], [top], [top_arm_l], [-mid]], [m, n, m, n])
    geo.synchronize()
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh, _walls_only)
    return {}


def u_tfi(gmsh, n: int = 13, outer_share: float = 0.25) -> dict:
    """A U-shaped TFI quad grid (one transfinite block) with poor cells at its inner corners.

    The U is gallery's horseshoe: inner path (-1, -2), (-1, 0), (1, 0), (1, -2), outer path
    (-2, -2), (-2, 1), (2, 1), (2, -2); one transfinite surface whose sides are the two
    paths (three curves each) and the two ends, n nodes across and 5 (n - 1) + 1 along. Each
    inner leg has a third of the cells along; each outer leg only ``outer_share`` of them,
    so the grid lines from the inner corners run obliquely to the outer path.
    """
    geo = gmsh.model.geo
    inner = [(-1, -2), (-1, 0), (1, 0), (1, -2)]
    outer = [(-2, -2), (-2, 1), (2, 1), (2, -2)]
    pi = [geo.addPoint(x, y, 0.0) for x, y in inner]
    po = [geo.addPoint(x, y, 0.0) for x, y in outer]
    inner_lines = [geo.addLine(pi[k], pi[k + 1]) for k in range(3)]
    outer_lines = [geo.addLine(po[k + 1], po[k]) for k in reversed(range(3))]
    ends = [geo.addLine(pi[3], po[3]), geo.addLine(po[0], pi[0])]
    along = 5 * (n - 1)  # cells along the U
    leg_in, leg_out = round(along / 3), round(outer_share * along)
    for curve, cells in zip(inner_lines, [leg_in, along - 2 * leg_in, leg_in], strict=True):
        geo.mesh.setTransfiniteCurve(curve, cells + 1)
    for curve, cells in zip(outer_lines, [leg_out, along - 2 * leg_out, leg_out], strict=True):
        geo.mesh.setTransfiniteCurve(curve, cells + 1)
    for curve in ends:
        geo.mesh.setTransfiniteCurve(curve, n)
    surface = geo.addPlaneSurface([geo.addCurveLoop(inner_lines + [ends[0]] + outer_lines
                                                    + [ends[1]])])
    geo.mesh.setTransfiniteSurface(surface, cornerTags=[pi[0], pi[3], po[3], po[0]])
    geo.mesh.setRecombine(2, surface)
    geo.synchronize()
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh, _walls_only)
    return {}


ELLIPSE = {"centre": DFG["centre"], "axes": (0.09, 0.035)}


def _ellipse_hole(gmsh) -> int:
    """The elliptical hole of the boundary-motion cases (OpenCASCADE disk)."""
    return gmsh.model.occ.addDisk(*ELLIPSE["centre"], 0.0, *ELLIPSE["axes"])


def ellipse_triangles(gmsh, h: float = 0.04) -> dict:
    """The DFG channel with an elliptical hole (0.09 x 0.035), frontal triangles."""
    _dfg_geometry(gmsh, _ellipse_hole)
    _dfg_refined(gmsh, h, factor=3.0)
    _options(gmsh, Algorithm=6)
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh)
    return {}


def ellipse_quads(gmsh, h: float = 0.03) -> dict:
    """The elliptical-hole channel in all quads (Algorithm 8, blossom full-quad)."""
    _dfg_geometry(gmsh, _ellipse_hole)
    _dfg_refined(gmsh, h, factor=3.0)
    _options(gmsh, Algorithm=8, RecombineAll=1, RecombinationAlgorithm=3)
    gmsh.model.mesh.generate(2)
    _physical_groups(gmsh)
    return {}


CASES: dict[str, Callable] = {
    "plate-two-holes": plate_two_holes,
    "split-delaunay": split_rectangle_delaunay,
    "dfg-quads": dfg_quads,
    "dfg-mixed": dfg_mixed,
    "dfg-triangles": dfg_triangles,
    "blossom-hole": blossom_hole,
    "tfi-unstructured-mixed": tfi_unstructured_mixed,
    "tfi-unstructured-quads": tfi_unstructured_quads,
    "boundary-layer": boundary_layer,
    "boundary-layer-triangles": boundary_layer_triangles,
    "airfoil-layer": airfoil_layer,
    "airfoil-layer-triangles": airfoil_layer_triangles,
    "plate-hole-p2": plate_hole_p2,
    "dfg-quads-p2": dfg_quads_p2,
    "t11-quads": t11_quads,
    "l-tfi": l_tfi,
    "u-tfi": u_tfi,
    "ellipse-triangles": ellipse_triangles,
    "ellipse-quads": ellipse_quads,
}

# Coarser sizes (each builder's own size parameter): the tests' and bench_quality --quick's.
SMALL = {
    "plate-two-holes": {"h": 0.1}, "split-delaunay": {"h": 0.12}, "dfg-quads": {"h": 0.05},
    "dfg-mixed": {"h": 0.05}, "dfg-triangles": {"h": 0.07}, "blossom-hole": {"h": 0.1},
    "tfi-unstructured-mixed": {"n": 13}, "tfi-unstructured-quads": {"n": 13},
    "boundary-layer": {"h": 0.07}, "boundary-layer-triangles": {"h": 0.07},
    "airfoil-layer": {"h": 0.4}, "airfoil-layer-triangles": {"h": 0.4},
    "plate-hole-p2": {"h": 0.12}, "dfg-quads-p2": {"h": 0.07}, "t11-quads": {"scale": 0.08},
    "l-tfi": {"n": 9}, "u-tfi": {"n": 9}, "ellipse-triangles": {"h": 0.07},
    "ellipse-quads": {"h": 0.06},
}

# Clean cases whose input already has cells with det J <= 0 somewhere (by construction).
DEGENERATE = {"l-tfi": "one cell has a 180-degree corner at the re-entrant corner (det J = 0)"}

# Boundary motions: name -> (clean case, kind, parameter). The hole's boundary nodes are
# rotated about the hole's centre by the angle (degrees) or shifted along x by the distance.
MOTIONS: dict[str, tuple[str, str, float]] = {
    "ellipse-triangles-rotate40": ("ellipse-triangles", "rotate", 40.0),
    "ellipse-triangles-rotate90": ("ellipse-triangles", "rotate", 90.0),
    "ellipse-quads-rotate40": ("ellipse-quads", "rotate", 40.0),
    "ellipse-quads-rotate90": ("ellipse-quads", "rotate", 90.0),
    "dfg-triangles-shift": ("dfg-triangles", "shift", 2 * DFG["radius"]),
    "dfg-quads-shift": ("dfg-quads", "shift", 2 * DFG["radius"]),
}


# ---------------------------------------------------------------------------------------------
# Mesh data, inversion count, folding and boundary motion (on the current gmsh model)


def _elements(gmsh) -> list[tuple[int, np.ndarray, np.ndarray, int]]:
    """(gmsh type, element tags, node tags per element, surface) of every 2D element block."""
    blocks = []
    for _, surface in gmsh.model.getEntities(2):
        types, tags, nodes = gmsh.model.mesh.getElements(2, surface)
        for kind, t, n in zip(types, tags, nodes, strict=True):
            blocks.append((int(kind), t, n.reshape(len(t), -1).astype(np.int64), surface))
    return blocks


def _positions(gmsh) -> dict:
    """Position (x, y) of every node, by gmsh node tag."""
    tags, coords, _ = gmsh.model.mesh.getNodes()
    return dict(zip(tags.astype(np.int64).tolist(), coords.reshape(-1, 3)[:, :2], strict=True))


def count_inverted_gmsh(gmsh) -> int:
    """Cells of the current model whose det J <= 0 (relative to their surface) somewhere.

    det J is sampled at each cell's nodes and at Gauss points of degree 4; each surface's
    orientation is the sign of its total corner-polygon area.
    """
    x = _positions(gmsh)
    dets, areas = [], {}
    for kind, _, nodes, surface in _elements(gmsh):
        corners = _ELEMENTS[kind][2]
        p = np.array([[x[t] for t in row[:corners]] for row in nodes])
        q = np.roll(p, -1, axis=1)
        areas[surface] = areas.get(surface, 0.0) + 0.5 * np.sum(
            p[..., 0] * q[..., 1] - q[..., 0] * p[..., 1])
        local = gmsh.model.mesh.getElementProperties(kind)[4]
        gauss, _ = gmsh.model.mesh.getIntegrationPoints(kind, "Gauss4")
        points = np.concatenate([local.reshape(-1, 2), gauss.reshape(-1, 3)[:, :2]])
        points = np.column_stack([points, np.zeros(len(points))]).ravel()
        # gmsh's own getJacobians gives |det J| for surface cells: the sign is computed here.
        _, grads, _ = gmsh.model.mesh.getBasisFunctions(kind, points, "GradLagrange")
        grads = grads.reshape(len(points) // 3, -1, 3)[..., :2]  # (points, nodes, 2)
        xn = np.array([[x[t] for t in row] for row in nodes])  # (cells, nodes, 2)
        J = np.einsum("cni,pna->cpia", xn, grads)
        dets.append((surface, J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]))
    return int(sum(np.sum(np.any(d * np.sign(areas[s]) <= 0.0, axis=1)) for s, d in dets))


def _corner_cycles(gmsh) -> list[np.ndarray]:
    """Corner node tags of every 2D element, counter-clockwise or not, per block."""
    return [nodes[:, : _ELEMENTS[kind][2]] for kind, _, nodes, _ in _elements(gmsh)]


def boundary_node_tags(gmsh) -> np.ndarray:
    """Tags of the nodes on boundary edges (edges of one cell), mid-edge nodes included."""
    edges, mids = [], []
    for kind, _, nodes, _ in _elements(gmsh):
        _, degree, corners = _ELEMENTS[kind]
        for k in range(corners):
            edges.append(np.sort(nodes[:, [k, (k + 1) % corners]], axis=1))
            mids.append(nodes[:, corners + k] if degree == 2 else np.full(len(nodes), -1))
    edges, mids = np.concatenate(edges), np.concatenate(mids)
    _, inverse, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    once = counts[inverse.ravel()] == 1
    tags = np.concatenate([edges[once].ravel(), mids[once]])
    return np.unique(tags[tags >= 0])


def _fold(gmsh, count: int = _FOLD_COUNT, seed: int = _FOLD_SEED) -> list[int]:
    """Push ``count`` interior vertices across a neighbouring cell's edge; moved node tags.

    A vertex qualifies if no cell round it touches the boundary (so it stays inside the
    domain), and the chosen vertices share no cells (the folds are separate). Each crosses
    the line through its two neighbours in one adjacent cell, chosen at random, to half its
    distance from the line on the far side: that cell's corner at the vertex turns inside
    out (a full reflection would put it on the far corner of a parallelogram cell). For
    order 2, the mid-edge nodes of the vertex's edges go to the new edges' midpoints and a
    9-node quad's centre to its bilinear place.
    """
    x = _positions(gmsh)
    blocks = _elements(gmsh)
    boundary = set(boundary_node_tags(gmsh).tolist())
    cells = [(kind, row) for kind, _, nodes, _ in blocks for row in nodes]
    around: dict[int, list[int]] = {}
    for c, (kind, row) in enumerate(cells):
        for t in row[: _ELEMENTS[kind][2]]:
            around.setdefault(int(t), []).append(c)
    eligible = sorted(
        v for v, cs in around.items()
        if v not in boundary and not any(int(t) in boundary for c in cs for t in cells[c][1])
    )
    rng = np.random.default_rng(seed)
    rng.shuffle(eligible)
    used: set[int] = set()
    moved, folded = [], 0
    for v in eligible:
        if folded == count:
            break
        near = {c2 for c in around[v] for t in cells[c][1][: _ELEMENTS[cells[c][0]][2]]
                for c2 in around[int(t)]}
        if near & used:
            continue
        used |= near
        kind, row = cells[around[v][rng.integers(len(around[v]))]]
        corners = list(row[: _ELEMENTS[kind][2]])
        k = corners.index(v)
        a, b = x[int(corners[k - 1])], x[int(corners[(k + 1) % len(corners)])]
        d = b - a
        foot = a + np.dot(x[v] - a, d) / np.dot(d, d) * d
        new = foot + _FOLD_DEPTH * (foot - x[v])
        gmsh.model.mesh.setNode(v, [*new, 0.0], [])
        x[v] = new
        moved.append(v)
        folded += 1
        for c in around[v]:
            moved += _follow(gmsh, x, *cells[c], v)
    return sorted(set(moved))


def _follow(gmsh, x: dict, kind: int, row: np.ndarray, v: int) -> list[int]:
    """Straighten an order-2 cell's nodes round its moved vertex v; the moved node tags."""
    # gmsh numbering: the mid-edge node of corners (k, k + 1) is node corners + k; a 9-node
    # quad's last node is its centre.
    _, degree, corners = _ELEMENTS[kind]
    if degree == 1:
        return []
    moved = []
    for k in range(corners):
        if v in (row[k], row[(k + 1) % corners]):
            mid = int(row[corners + k])
            x[mid] = 0.5 * (x[int(row[k])] + x[int(row[(k + 1) % corners])])
            gmsh.model.mesh.setNode(mid, [*x[mid], 0.0], [])
            moved.append(mid)
    if len(row) == 9:
        centre = int(row[8])
        x[centre] = (0.5 * sum(x[int(t)] for t in row[4:8])
                     - 0.25 * sum(x[int(t)] for t in row[:4]))
        gmsh.model.mesh.setNode(centre, [*x[centre], 0.0], [])
        moved.append(centre)
    return moved


def hole_node_tags(gmsh) -> np.ndarray:
    """Tags of the nodes of the physical curve group ``hole``."""
    for dim, tag in gmsh.model.getPhysicalGroups(1):
        if gmsh.model.getPhysicalName(dim, tag) == "hole":
            return gmsh.model.mesh.getNodesForPhysicalGroup(dim, tag)[0].astype(np.int64)
    raise ValueError("the model has no physical curve group 'hole'")


def moved_hole(xy: np.ndarray, kind: str, value: float, centre) -> np.ndarray:
    """Hole node positions after a boundary motion: rotation (degrees) or shift along x."""
    if kind == "shift":
        return xy + np.array([value, 0.0])
    angle = np.radians(value)
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return (xy - centre) @ rotation.T + centre


def _move_hole(gmsh, kind: str, value: float, centre) -> list[int]:
    """Apply a boundary motion to the hole's nodes; the moved node tags."""
    x = _positions(gmsh)
    tags = hole_node_tags(gmsh)
    new = moved_hole(np.array([x[int(t)] for t in tags]), kind, value, np.asarray(centre))
    for t, p in zip(tags, new, strict=True):
        gmsh.model.mesh.setNode(int(t), [*p, 0.0], [])
    return tags.tolist()


# ---------------------------------------------------------------------------------------------
# Building


def _record(gmsh, name: str, path: pathlib.Path, folded: bool, notes: str, moved, meta: dict
            ) -> CorpusMesh:
    """Write the current model to ``path`` (msh 4.1) and describe it."""
    blocks = _elements(gmsh)
    kinds = sorted({kind for kind, *_ in blocks})
    cell_types = tuple(sorted({_ELEMENTS[k][0] for k in kinds}))
    order = max(_ELEMENTS[k][1] for k in kinds)
    inverted = count_inverted_gmsh(gmsh)
    if order == 2 and not folded:
        notes += (f" gmsh's own order-2 mesh has {inverted} invalid cells." if inverted else
                  " gmsh's own order-2 mesh is valid.")
    _options(gmsh, MshFileVersion=4.1, Binary=0)
    gmsh.write(str(path))
    return CorpusMesh(
        name=name, path=path, cell_types=cell_types, order=order, mixed=len(cell_types) > 1,
        folded=folded, notes=notes, cells=sum(len(tags) for _, tags, _, _ in blocks),
        nodes=len(np.unique(np.concatenate([nodes.ravel() for *_, nodes, _ in blocks]))),
        inverted=inverted, moved=tuple(int(t) for t in moved), meta=dict(meta),
    )


def _build_rank0(name: str, folder: pathlib.Path, folded: bool, size: dict
                 ) -> list[CorpusMesh]:
    """Mesh a case in a fresh gmsh session and write it; then its fold or motion, if asked.

    A folded variant is written in the same session as its clean mesh, so the two share
    node tags: gmsh's boundary-layer meshes number their nodes differently from run to run.
    A boundary motion writes only the moved mesh (its base cases are reproducible).
    """
    motion = MOTIONS.get(name)
    base = motion[0] if motion else name
    if base not in CASES:
        raise KeyError(f"unknown corpus case {name!r}; choose from "
                       f"{', '.join([*CASES, *MOTIONS])}")
    builder = CASES[base]
    records = []
    with gmsh_session() as gmsh:
        gmsh.model.add(base)
        meta = builder(gmsh, **size) or {}
        notes = builder.__doc__.strip().splitlines()[0]
        if base in DEGENERATE:
            notes += f" Degenerate input: {DEGENERATE[base]}."
        if not motion:
            records.append(_record(gmsh, base, folder / f"{base}.msh", False, notes, (), meta))
        if motion:
            _, kind, value = motion
            centre = ELLIPSE["centre"] if base.startswith("ellipse") else DFG["centre"]
            moved = _move_hole(gmsh, kind, value, centre)
            meta["motion"] = (kind, tuple(centre), value)
            what = f"rotated by {value:g} degrees" if kind == "rotate" else f"shifted by {value:g}"
            notes += f" Hole nodes {what}, interior nodes kept."
            records.append(_record(gmsh, name, folder / f"{name}.msh", True, notes, moved, meta))
        elif folded:
            moved = _fold(gmsh)
            notes += f" Folded: {len(moved)} nodes moved (seed {_FOLD_SEED})."
            records.append(_record(gmsh, f"{name}-folded", folder / f"{name}-folded.msh", True,
                                   notes, moved, meta))
    return records


def _on_rank0(comm: MPI.Comm, function: Callable, *args):
    """``function(*args)`` on rank 0, its result (or exception) broadcast to every rank."""
    result, error = None, None
    if comm.rank == 0:
        try:
            result = function(*args)
        except Exception as exc:  # the other ranks must not wait for a crashed build
            error = exc
    result, error = comm.bcast((result, error), root=0)
    if error is not None:
        raise error
    return result


def build(name: str, folder: str | pathlib.Path, *, folded: bool = False,
          comm: MPI.Comm = MPI.COMM_WORLD, **size) -> CorpusMesh:
    """Build one corpus mesh into ``folder`` (on rank 0; every rank gets the record).

    Args:
        name: a key of ``CASES`` or ``MOTIONS`` (boundary motions are folded by nature:
            ``folded`` is ignored for them).
        folder: an existing folder, the same path on every rank.
        folded: return the folded variant ``<name>-folded.msh`` (its clean mesh
            ``<name>.msh`` is written beside it, from the same gmsh run).
        comm: the ranks that receive the record.
        **size: the builder's size parameters (``h`` or ``n``; see each builder).
    """
    return _on_rank0(comm, _build_rank0, name, pathlib.Path(folder), folded, size)[-1]


def build_pair(name: str, folder: str | pathlib.Path, comm: MPI.Comm = MPI.COMM_WORLD,
               **size) -> tuple[CorpusMesh, CorpusMesh]:
    """The clean mesh of a case and its folded variant, from one gmsh run."""
    clean, folded = _on_rank0(comm, _build_rank0, name, pathlib.Path(folder), True, size)
    return clean, folded


def build_all(folder: str | pathlib.Path, comm: MPI.Comm = MPI.COMM_WORLD) -> list[CorpusMesh]:
    """Every case clean and folded, then every boundary motion, at default sizes."""
    records = [m for name in CASES for m in build_pair(name, folder, comm)]
    return records + [build(name, folder, comm=comm) for name in MOTIONS]
