"""A corpus of 3D gmsh meshes, clean and folded, beside the 2D one (:mod:`ufl_smooth.corpus`).

Every case is an OpenCASCADE model meshed by gmsh and written as a .msh 4.1 file with
physical groups: a volume group ``domain`` and surface groups for the boundary (named by
where each surface lies: ``bottom``, ``top``, ``sides``, ``hole``, ...). The cases:

- ``extruded-holes``: hexahedra, a plate with two holes meshed in quadrilaterals (Delaunay
  and blossom full-quad recombination) and extruded in layers with ``recombine=True``;
- ``boolean-solid``: tetrahedra of a box fused with a cylindrical boss, a spherical cavity
  and a bore cut out, refined near the cavity by a Distance + Threshold field;
- ``sphere-hole-p2``: order-2 tetrahedra of a coarse ball with a cylindrical bore, with
  gmsh's curved boundary nodes; gmsh's own mesh has invalid cells (det J <= 0 somewhere);
- ``shell-p2``: order-2 tetrahedra of a thin spherical shell (inner radius 0.85), also
  invalid as gmsh makes it.

Each clean case has a folded variant, as in 2D: a few interior vertices none of whose cells
touches the boundary are pushed across the plane of their three edge neighbours in one cell
(:func:`ufl_smooth.meshes.fold_vertices`); the order-2 nodes of the cells round a moved
vertex follow their cell's affine map (those cells are inside, hence straight). A case too
thin to have such vertices (``shell-p2``) has no folded variant. Inverted cells are counted
by :func:`ufl_smooth.quality.count_inverted` (det J at nodes and quadrature points) on a
mesh of rank 0 alone. Meshes are built on rank 0 and the records broadcast.

Usage::

    from ufl_smooth import corpus3d
    clean, folded = corpus3d.build_pair("boolean-solid", folder)
    records = corpus3d.build_all(folder, small=True)
"""

import pathlib
from collections.abc import Callable

import numpy as np
from mpi4py import MPI

from ufl_smooth.corpus import (
    _FOLD_COUNT,
    _FOLD_SEED,
    CorpusMesh,
    _background,
    _on_rank0,
    _options,
    _size_from_fields_only,
)
from ufl_smooth.io import gmsh_session, model_arrays
from ufl_smooth.meshes import create_mesh, fold_vertices

CORNERS = {"tetrahedron": 4, "hexahedron": 8}
PLATE_HOLES = [(0.55, 0.5, 0.2), (1.4, 0.45, 0.25)]  # (x, y, r) in the 2 x 1 plate
CAVITY = (0.6, 0.5, 0.5, 0.22)  # the boolean solid's spherical cavity (x, y, z, r)
BORE = (1.4, 0.5, 0.12)  # and its bore along z (x, y, r)


# ---------------------------------------------------------------------------------------------
# Physical groups


def _physical_groups(gmsh, namer: Callable) -> None:
    """A volume group ``domain`` (tag 1) and surface groups named by ``namer`` (tags 10, ...).

    ``namer(box, domain_box)`` names a boundary surface from its bounding box and the
    domain's (each ``(xmin, ymin, zmin, xmax, ymax, zmax)``).
    """
    model = gmsh.model
    volumes = [tag for _, tag in model.getEntities(3)]
    domain_box = np.array([model.getBoundingBox(3, v) for v in volumes])
    domain_box = (*domain_box[:, :3].min(axis=0), *domain_box[:, 3:].max(axis=0))
    groups: dict[str, list[int]] = {}
    for _, surface in model.getBoundary([(3, v) for v in volumes], combined=True,
                                        oriented=False):
        name = namer(model.getBoundingBox(2, abs(surface)), domain_box)
        groups.setdefault(name, []).append(abs(surface))
    model.setPhysicalName(3, model.addPhysicalGroup(3, volumes, 1), "domain")
    for k, (name, surfaces) in enumerate(sorted(groups.items())):
        model.setPhysicalName(2, model.addPhysicalGroup(2, surfaces, 10 + k), name)


def _box_names(box, domain_box, tol: float = 1e-5) -> str:
    """``bottom`` (z = zmin), ``top`` (z = zmax), ``sides`` (on the bounding box) or ``hole``."""
    if abs(box[5] - domain_box[2]) < tol:
        return "bottom"
    if abs(box[2] - domain_box[5]) < tol:
        return "top"
    on_side = [abs(box[3] - domain_box[0]) < tol, abs(box[0] - domain_box[3]) < tol,
               abs(box[4] - domain_box[1]) < tol, abs(box[1] - domain_box[4]) < tol]
    return "sides" if any(on_side) else "hole"


def _radius_names(inner: float) -> Callable:
    """``inner`` for surfaces within radius ``inner`` of the origin, ``outer`` otherwise."""
    def names(box, domain_box, tol: float = 1e-5) -> str:
        return "inner" if max(np.abs(box)) <= inner + tol else "outer"
    return names


def _solid_names(box, domain_box, tol: float = 1e-3) -> str:
    """``cavity`` (in the sphere's box), ``bore`` (in the bore's x, y box) or ``outer``."""
    x, y, z, r = CAVITY
    if np.all(np.abs(np.array(box) - [x, y, z, x, y, z]) <= r + tol):
        return "cavity"
    bore = np.array([BORE[0] - BORE[2], BORE[1] - BORE[2], BORE[0] + BORE[2], BORE[1] + BORE[2]])
    return "bore" if np.all(np.abs(np.take(box, [0, 1, 3, 4]) - bore) <= tol) else "outer"


def _ball_names(box, domain_box, tol: float = 1e-5) -> str:
    """``bore`` for the cylinder's surface (inside |y|, |z| <= 0.3), ``sphere`` otherwise."""
    return "bore" if max(abs(box[1]), abs(box[2]), box[4], box[5]) <= 0.3 + tol else "sphere"


# ---------------------------------------------------------------------------------------------
# The cases: each builds, meshes and labels the current gmsh model; returns its meta dict.


def extruded_holes(gmsh, h: float = 0.12, layers: int = 8, thickness: float = 0.6) -> dict:
    """Hexahedra: a 2 x 1 plate with two holes in recombined quads, extruded in layers.

    Delaunay triangles (Algorithm 5) merged by the blossom full-quad recombination
    (RecombinationAlgorithm 3) make the plate all quads (Frontal-Delaunay for quads leaves
    two triangles, hence prisms, at h = 0.2); ``occ.extrude`` with
    ``recombine=True`` and ``layers`` element layers over ``thickness`` turns them into
    hexahedra.
    """
    occ = gmsh.model.occ
    disks = [(2, occ.addDisk(x, y, 0.0, r, r)) for x, y, r in PLATE_HOLES]
    (plate,), _ = occ.cut([(2, occ.addRectangle(0.0, 0.0, 0.0, 2.0, 1.0))], disks)
    occ.extrude([plate], 0.0, 0.0, thickness, numElements=[layers], recombine=True)
    occ.synchronize()
    _options(gmsh, Algorithm=5, RecombineAll=1, RecombinationAlgorithm=3, MeshSizeMax=h,
             MeshSizeMin=h / 2)
    gmsh.model.mesh.generate(3)
    _physical_groups(gmsh, _box_names)
    return {"holes": PLATE_HOLES, "thickness": thickness}


def boolean_solid(gmsh, h: float = 0.2) -> dict:
    """Tetrahedra: a box fused with a cylindrical boss, minus a spherical cavity and a bore.

    The box [0, 2] x [0, 1] x [0, 1] is fused with a boss (radius 0.3, height 0.4) on its top
    at (1.4, 0.5); a sphere (radius 0.22 at (0.6, 0.5, 0.5)) and a bore through the boss
    (radius 0.12, along z) are cut out. A Distance + Threshold field on the cavity's surface
    refines it to h / 3.
    """
    occ = gmsh.model.occ
    box = occ.addBox(0.0, 0.0, 0.0, 2.0, 1.0, 1.0)
    boss = occ.addCylinder(1.4, 0.5, 1.0, 0.0, 0.0, 0.4, 0.3)
    (solid,), _ = occ.fuse([(3, box)], [(3, boss)])
    cavity = occ.addSphere(*CAVITY)
    bore = occ.addCylinder(BORE[0], BORE[1], -0.1, 0.0, 0.0, 1.6, BORE[2])
    occ.cut([solid], [(3, cavity), (3, bore)])
    occ.synchronize()
    x, y, z, r = CAVITY
    near = gmsh.model.getEntitiesInBoundingBox(x - r - 1e-3, y - r - 1e-3, z - r - 1e-3,
                                               x + r + 1e-3, y + r + 1e-3, z + r + 1e-3, 2)
    field = gmsh.model.mesh.field
    distance = field.add("Distance")
    field.setNumbers(distance, "SurfacesList", [tag for _, tag in near])
    threshold = field.add("Threshold")
    for key, value in {"InField": distance, "SizeMin": h / 3, "SizeMax": h, "DistMin": 0.02,
                       "DistMax": 0.5}.items():
        field.setNumber(threshold, key, value)
    _background(gmsh, threshold)
    _size_from_fields_only(gmsh)
    gmsh.model.mesh.generate(3)
    _physical_groups(gmsh, _solid_names)
    return {"sphere": CAVITY}


def sphere_hole_p2(gmsh, h: float = 0.35) -> dict:
    """Order-2 tetrahedra of a unit ball with a bore (radius 0.3, along x), gmsh's curved nodes.

    Coarse (h = 0.5): gmsh places the boundary mid-edge nodes on the sphere and the bore, and
    some of its own curved cells come out with det J <= 0 somewhere.
    """
    occ = gmsh.model.occ
    occ.cut([(3, occ.addSphere(0.0, 0.0, 0.0, 1.0))],
            [(3, occ.addCylinder(-1.5, 0.0, 0.0, 3.0, 0.0, 0.0, 0.3))])
    occ.synchronize()
    _options(gmsh, MeshSizeMax=h, MeshSizeMin=h)
    gmsh.model.mesh.generate(3)
    gmsh.model.mesh.setOrder(2)
    _physical_groups(gmsh, _ball_names)
    return {"sphere": (0.0, 0.0, 0.0, 1.0)}


def shell_p2(gmsh, h: float = 0.4, inner: float = 0.85) -> dict:
    """Order-2 tetrahedra of a thin spherical shell (radii ``inner`` and 1), gmsh's curved nodes.

    One or two cells across the thickness: gmsh's curved cells are invalid in places.
    """
    occ = gmsh.model.occ
    occ.cut([(3, occ.addSphere(0.0, 0.0, 0.0, 1.0))], [(3, occ.addSphere(0.0, 0.0, 0.0, inner))])
    occ.synchronize()
    _options(gmsh, MeshSizeMax=h, MeshSizeMin=h)
    gmsh.model.mesh.generate(3)
    gmsh.model.mesh.setOrder(2)
    _physical_groups(gmsh, _radius_names(inner))
    return {"radii": (inner, 1.0)}


CASES: dict[str, Callable] = {
    "extruded-holes": extruded_holes,
    "boolean-solid": boolean_solid,
    "sphere-hole-p2": sphere_hole_p2,
    "shell-p2": shell_p2,
}

# Coarser sizes: the tests'.
SMALL = {"extruded-holes": {"h": 0.4, "layers": 5}, "boolean-solid": {"h": 0.3},
         "sphere-hole-p2": {"h": 0.35}, "shell-p2": {"h": 0.4}}

# Clean cases that gmsh itself makes invalid (curved order-2 cells with det J <= 0).
INVALID_FROM_GMSH = {"sphere-hole-p2", "shell-p2"}
# Cases without interior vertices clear of the boundary: no folded variant.
UNFOLDABLE = {"shell-p2"}


# ---------------------------------------------------------------------------------------------
# Inversion count and folding (on the current gmsh model)


def count_inverted_arrays(x: np.ndarray, cells: np.ndarray, cell: str, degree: int) -> int:
    """Cells with det J <= 0 (against their orientation) at a node or quadrature point."""
    from ufl_smooth.coordinates import coordinate_function
    from ufl_smooth.orientation import mesh_orientation
    from ufl_smooth.quality import count_inverted

    X = coordinate_function(create_mesh(MPI.COMM_SELF, cells, x, cell, degree))
    return count_inverted(X, mesh_orientation(X))


def fold(gmsh, count: int = _FOLD_COUNT, seed: int = _FOLD_SEED) -> list[int]:
    """Fold ``count`` interior vertices of the current model; the moved node tags.

    Hexahedra by :func:`~ufl_smooth.meshes.fold_vertices` (none of the vertex's cells touches
    the boundary); tetrahedra by :func:`fold_tetrahedra`, which needs only the cell across the
    face it crosses, so coarse meshes of thin solids can be folded too. For order 2 the
    mid-edge nodes of the moved vertices' edges (inside the domain) go to the new midpoints.
    """
    tags, x, cells, cell, degree = model_arrays(gmsh)
    corners = cells[:, : CORNERS[cell]]
    if cell == "hexahedron":
        if degree > 1:
            raise ValueError("folds of order-2 hexahedra are not made")
        new = fold_vertices(x, corners, cell, count, seed)
    else:
        new = fold_tetrahedra(x, cells, count, seed)
    rows = np.flatnonzero(np.any(new != x, axis=1))
    for row in rows:
        gmsh.model.mesh.setNode(int(tags[row]), new[row].tolist(), [])
    return tags[rows].tolist()


def fold_tetrahedra(x: np.ndarray, cells: np.ndarray, count: int = _FOLD_COUNT,
                    seed: int = _FOLD_SEED) -> np.ndarray:
    """Push ``count`` interior vertices of a tetrahedral mesh (order 1 or 2) across a face.

    A vertex off the boundary crosses the plane of the face opposite it in one of its cells
    (chosen at random) to half its distance from it on the far side, as
    :func:`~ufl_smooth.meshes.fold_vertices` does, provided that face is shared with another
    cell and the new position lies inside that cell (so inside the domain, however close to
    the boundary): the first cell turns inside out. The chosen vertices share no cells. For
    order 2, the mid-edge nodes of the vertex's edges go to the new edges' midpoints (the
    edges are inside: one end is the interior vertex). Returns the new nodes.
    """
    import basix

    from ufl_smooth.meshes import boundary_vertices

    corners = cells[:, :4]
    edges = np.array(basix.topology(basix.CellType.tetrahedron)[1])  # node 4 + e's ends
    x = x.copy()
    boundary = np.zeros(len(x), dtype=bool)
    boundary[boundary_vertices(corners, "tetrahedron")] = True
    faces = np.sort(corners[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]], axis=2)
    _, face_ids, counts = np.unique(faces.reshape(-1, 3), axis=0, return_inverse=True,
                                    return_counts=True)
    face_ids = face_ids.reshape(-1, 4)
    rng = np.random.default_rng(seed)
    candidates = np.unique(corners[~boundary[corners]])
    rng.shuffle(candidates)
    used = np.zeros(len(cells), dtype=bool)
    folded = 0
    for v in candidates:
        if folded == count:
            break
        around = np.flatnonzero(np.any(corners == v, axis=1))
        near = np.flatnonzero(np.any(np.isin(corners, corners[around]), axis=1))
        if used[near].any():
            continue
        for c in rng.permutation(around):
            local = int(np.flatnonzero(corners[c] == v)[0])
            face = face_ids[c, local]
            if counts[face] != 2:
                continue
            other = next(o for o in near if o != c and face in face_ids[o])
            a, b, d = x[np.delete(corners[c], local)]
            normal = np.cross(b - a, d - a)
            foot = x[v] - np.dot(x[v] - a, normal) / np.dot(normal, normal) * normal
            new = foot + 0.5 * (foot - x[v])
            p = x[corners[other]]
            weights = np.linalg.solve((p[1:] - p[0]).T, new - p[0])
            if min(weights.min(), 1 - weights.sum()) <= 0.0:
                continue  # the new place is not inside the cell across the face
            x[v] = new
            used[near] = True
            folded += 1
            for k, (i, j) in enumerate(edges if cells.shape[1] == 10 else []):
                ends = corners[around][:, [i, j]]
                at_v = np.any(ends == v, axis=1)
                mids = cells[around[at_v], 4 + k]
                x[mids] = 0.5 * (x[ends[at_v, 0]] + x[ends[at_v, 1]])
            break
    return x


def boundary_node_tags(gmsh) -> np.ndarray:
    """Tags of the nodes of the model's boundary surfaces (mid-edge and face nodes included)."""
    tags = [gmsh.model.mesh.getNodes(2, tag, includeBoundary=True)[0]
            for _, tag in gmsh.model.getEntities(2)]
    return np.unique(np.concatenate(tags).astype(np.int64))


# ---------------------------------------------------------------------------------------------
# Building


def _record(gmsh, name: str, path: pathlib.Path, folded: bool, notes: str, moved, meta: dict
            ) -> CorpusMesh:
    """Write the current model to ``path`` (msh 4.1) and describe it."""
    _, x, cells, cell, degree = model_arrays(gmsh)
    inverted = count_inverted_arrays(x, cells, cell, degree)
    if degree == 2 and not folded:
        notes += (f" gmsh's own order-2 mesh has {inverted} invalid cells." if inverted else
                  " gmsh's own order-2 mesh is valid.")
    _options(gmsh, MshFileVersion=4.1, Binary=0)
    gmsh.write(str(path))
    return CorpusMesh(name=name, path=path, cell_types=(cell,), order=degree, mixed=False,
                      folded=folded, notes=notes, cells=len(cells), nodes=len(x),
                      inverted=inverted, moved=tuple(int(t) for t in moved), meta=dict(meta))


def _build_rank0(name: str, folder: pathlib.Path, folded: bool, size: dict
                 ) -> list[CorpusMesh]:
    """Mesh a case in a fresh gmsh session and write it; then its folded variant, if asked."""
    if name not in CASES:
        raise KeyError(f"unknown 3D corpus case {name!r}; choose from {', '.join(CASES)}")
    if folded and name in UNFOLDABLE:
        raise ValueError(f"{name}: no interior vertex is clear of the boundary; no fold")
    builder = CASES[name]
    with gmsh_session() as gmsh:
        gmsh.model.add(name)
        meta = builder(gmsh, **size) or {}
        notes = builder.__doc__.strip().splitlines()[0]
        records = [_record(gmsh, name, folder / f"{name}.msh", False, notes, (), meta)]
        if folded:
            moved = fold(gmsh)
            notes += f" Folded: {len(moved)} nodes moved (seed {_FOLD_SEED})."
            records.append(_record(gmsh, f"{name}-folded", folder / f"{name}-folded.msh", True,
                                   notes, moved, meta))
    return records


def build(name: str, folder: str | pathlib.Path, *, comm: MPI.Comm = MPI.COMM_WORLD,
          **size) -> CorpusMesh:
    """Build one clean 3D corpus mesh into ``folder`` (on rank 0; every rank gets the record)."""
    return _on_rank0(comm, _build_rank0, name, pathlib.Path(folder), False, size)[0]


def build_pair(name: str, folder: str | pathlib.Path, comm: MPI.Comm = MPI.COMM_WORLD,
               **size) -> tuple[CorpusMesh, CorpusMesh]:
    """The clean mesh of a case and its folded variant, from one gmsh run."""
    clean, folded = _on_rank0(comm, _build_rank0, name, pathlib.Path(folder), True, size)
    return clean, folded


def build_all(folder: str | pathlib.Path, comm: MPI.Comm = MPI.COMM_WORLD,
              small: bool = False) -> list[CorpusMesh]:
    """Every case, clean and (where it can be) folded; at the default or the ``SMALL`` sizes."""
    records = []
    for name in CASES:
        size = SMALL[name] if small else {}
        if name in UNFOLDABLE:
            records.append(build(name, folder, comm=comm, **size))
        else:
            records.extend(build_pair(name, folder, comm, **size))
    return records
