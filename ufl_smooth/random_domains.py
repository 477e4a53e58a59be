"""Random gmsh domains by seed: meshes that nobody chose, for tests and benchmarks.

Each seed gives one domain and one way of meshing it, all drawn from ``numpy``'s generator
with that seed: a star-shaped outline of 7 to 13 random vertices joined by straight lines or
one closed B-spline, up to two elliptic holes, sometimes split in two surfaces by a line;
a mesh size, sometimes a size field graded towards the boundary, one of gmsh's 2D
algorithms, triangles, recombined quadrilaterals or a mix, order 1 or 2, and half the time
a fold (``corpus``'s: interior vertices pushed across a neighbouring cell's edge). The
file has the corpus's physical groups: ``domain`` and ``boundary``.

Usage::

    from ufl_smooth import random_domains
    record = random_domains.build(8, folder)  # a corpus.CorpusMesh
"""

import pathlib

import numpy as np
from mpi4py import MPI

from ufl_smooth import corpus
from ufl_smooth.io import gmsh_session

CELLS = ("triangles", "quadrilaterals", "mixed")


def _outline(gmsh, rng) -> int:
    """The star-shaped outer surface: vertices at random angles and radii 0.7-1.3."""
    occ, n = gmsh.model.occ, int(rng.integers(7, 14))
    angles, radii = np.sort(rng.uniform(0.0, 2.0 * np.pi, n)), rng.uniform(0.7, 1.3, n)
    points = [occ.addPoint(r * np.cos(t), r * np.sin(t), 0.0)
              for r, t in zip(radii, angles, strict=True)]
    if rng.random() < 0.5:
        curves = [occ.addBSpline([*points, points[0]])]
    else:
        curves = [occ.addLine(points[i], points[(i + 1) % n]) for i in range(n)]
    return occ.addPlaneSurface([occ.addCurveLoop(curves)])


def _holes(gmsh, rng) -> list[int]:
    """Up to two rotated elliptic disks near the centre, apart from each other."""
    occ, placed, disks = gmsh.model.occ, [], []
    for _ in range(int(rng.integers(0, 3))):
        for _attempt in range(20):
            centre, a = rng.uniform(-0.3, 0.3, 2), rng.uniform(0.05, 0.15)
            b = a * rng.uniform(0.3, 1.0)
            if all(np.hypot(*(centre - c)) > a + r + 0.08 for c, r in placed):
                break
        else:
            continue
        placed.append((centre, a))
        disk = occ.addDisk(centre[0], centre[1], 0.0, a, b)
        occ.rotate([(2, disk)], centre[0], centre[1], 0.0, 0.0, 0.0, 1.0,
                   rng.uniform(0.0, np.pi))
        disks.append(disk)
    return disks


def _geometry(gmsh, rng) -> dict:
    """The domain, its physical groups; what was drawn."""
    occ = gmsh.model.occ
    outer, holes = _outline(gmsh, rng), _holes(gmsh, rng)
    if holes:
        occ.cut([(2, outer)], [(2, h) for h in holes])
    if rng.random() < 0.3:  # two surfaces, split by a line across the domain
        y = rng.uniform(-0.3, 0.3, 2)
        line = occ.addLine(occ.addPoint(-2.0, y[0], 0.0), occ.addPoint(2.0, y[1], 0.0))
        occ.fragment(occ.getEntities(2), [(1, line)])
    occ.synchronize()
    surfaces = [(2, tag) for _, tag in gmsh.model.getEntities(2)]
    edges = {abs(tag) for _, tag in gmsh.model.getBoundary(surfaces, oriented=False)}
    outside = [(1, tag) for _, tag in gmsh.model.getEntities(1) if tag not in edges]
    if outside:  # the split line's pieces beyond the outline
        gmsh.model.removeEntities(outside, recursive=True)
    walls = {abs(t) for _, t in gmsh.model.getBoundary(surfaces, combined=True,
                                                       oriented=False)}
    gmsh.model.setPhysicalName(2, gmsh.model.addPhysicalGroup(2, [t for _, t in surfaces]),
                               "domain")
    gmsh.model.setPhysicalName(1, gmsh.model.addPhysicalGroup(1, sorted(walls)), "boundary")
    return {"holes": len(holes), "surfaces": len(surfaces)}


def _size_field(gmsh, h: float) -> None:
    """Cells graded from h / 4 at the boundary to h at 0.3 from it."""
    field = gmsh.model.mesh.field
    distance = field.add("Distance")
    field.setNumbers(distance, "CurvesList", [t for _, t in gmsh.model.getEntities(1)])
    threshold = field.add("Threshold")
    for name, value in (("InField", distance), ("SizeMin", h / 4), ("SizeMax", h),
                        ("DistMin", 0.02), ("DistMax", 0.3)):
        field.setNumber(threshold, name, value)
    field.setAsBackgroundMesh(threshold)


def _mesh(gmsh, rng) -> dict:
    """Mesh the model as drawn; what was drawn."""
    drawn = {"h": float(rng.uniform(0.04, 0.09)), "graded": bool(rng.random() < 0.4),
             "algorithm": int(rng.choice([1, 5, 6, 8])), "cells": str(rng.choice(CELLS))}
    option = gmsh.option.setNumber
    option("Mesh.MeshSizeMax", drawn["h"])
    option("Mesh.MeshSizeMin", drawn["h"] / 5)
    if drawn["graded"]:
        _size_field(gmsh, drawn["h"])
    option("Mesh.Algorithm", drawn["algorithm"])
    if drawn["cells"] == "quadrilaterals":
        option("Mesh.RecombineAll", 1)
        option("Mesh.RecombinationAlgorithm", int(rng.choice([0, 1, 2, 3])))
        option("Mesh.SubdivisionAlgorithm", int(rng.random() < 0.3))
    elif drawn["cells"] == "mixed":  # the simple recombination leaves triangles where poor
        option("Mesh.RecombineAll", 1)
        option("Mesh.RecombinationAlgorithm", 0)
        option("Mesh.RecombineMinimumQuality", 0.5)
    gmsh.model.mesh.generate(2)
    drawn["order"] = 2 if rng.random() < 0.3 else 1
    gmsh.model.mesh.setOrder(drawn["order"])
    return drawn


def _build_rank0(seed: int, folder: pathlib.Path) -> corpus.CorpusMesh:
    """Draw, mesh and write the domain in a fresh gmsh session (rank 0)."""
    rng = np.random.default_rng(seed)
    with gmsh_session() as gmsh:
        name = f"random-{seed}"
        gmsh.model.add(name)
        drawn = _geometry(gmsh, rng) | _mesh(gmsh, rng)
        folded = bool(rng.random() < 0.5)
        moved = corpus._fold(gmsh, seed=seed) if folded else []
        name += "-folded" if folded else ""
        notes = (f"Random domain {seed}: " + ", ".join(f"{k} {v}" for k, v in drawn.items())
                 + (f"; folded: {len(moved)} nodes moved." if folded else "."))
        return corpus._record(gmsh, name, folder / f"{name}.msh", folded, notes, moved, drawn)


def build(seed: int, folder: str | pathlib.Path,
          comm: MPI.Comm = MPI.COMM_WORLD) -> corpus.CorpusMesh:
    """The mesh of random domain ``seed``, written into ``folder`` on rank 0.

    Every rank gets the record; its ``meta`` holds what was drawn.
    """
    return corpus._on_rank0(comm, _build_rank0, seed, pathlib.Path(folder))
