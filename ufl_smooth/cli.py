"""The ``ufl-smooth`` command: smooth a mesh file, report its quality, or build a test grid.

``ufl-smooth INPUT -o OUTPUT`` smooths, ``ufl-smooth quality FILE`` reports, ``ufl-smooth
gallery NAME -o FILE`` writes a test grid; ``python -m ufl_smooth`` is the same command.

Exit status: 0 for success; 1 for bad input or options (one line on stderr, nothing written);
2 for a smoothing run that did not converge (no output mesh is written then); 3 from
``quality`` when the mesh has inverted cells (the report is printed as usual).
"""

import argparse
import difflib
import json
import pathlib
import re
import sys
import warnings

from mpi4py import MPI

EXIT_INPUT, EXIT_UNCONVERGED, EXIT_INVERTED = 1, 2, 3
GALLERY_SUFFIXES = (".msh", ".xdmf", ".bp")
MAX_PLOT_PIXELS = 2**15  # per side


class CliError(Exception):
    """A user-facing error: printed as one line, exit status ``code``."""

    def __init__(self, message: str, code: int = EXIT_INPUT):
        super().__init__(message)
        self.code = code


class _Exit(Exception):
    """argparse is done (``--help``, ``--version``): leave ``main`` with ``status``."""

    def __init__(self, status: int):
        super().__init__(status)
        self.status = status


class _Parser(argparse.ArgumentParser):
    """An argparse parser that raises instead of exiting and prints on rank 0 only."""

    def error(self, message):
        raise CliError(message if self.prog == "ufl-smooth" else f"{self.prog}: {message}")

    def _print_message(self, message, file=None):
        if MPI.COMM_WORLD.rank == 0:
            super()._print_message(message, file)

    def exit(self, status=0, message=None):
        if message:
            self._print_message(message, sys.stderr)
        raise _Exit(status)


def _plot_size(text: str) -> tuple[float, float]:
    """``WIDTHxHEIGHT`` in inches, both positive."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*[xX]\s*(\d+(?:\.\d*)?|\.\d+)\s*", text)
    if match is None or min(float(match[1]), float(match[2])) <= 0:
        raise argparse.ArgumentTypeError(f"'{text}': give WIDTHxHEIGHT in inches, e.g. 12x6")
    return float(match[1]), float(match[2])


def _groups(text: str) -> tuple[int, ...]:
    """``3,4``: physical group tags."""
    try:
        groups = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}': give physical group tags, e.g. 3,4") from None
    return groups


def smooth_parser() -> argparse.ArgumentParser:
    """Options of ``ufl-smooth INPUT -o OUTPUT``."""
    import ufl_smooth
    from ufl_smooth.local_polish import POLISHES
    from ufl_smooth.options import LINEAR_SOLVERS, SOLVERS
    from ufl_smooth.smooth import METHODS
    from ufl_smooth.target import GHOST_RULES, TARGETS

    parser = _Parser(prog="ufl-smooth", description="Smooth and untangle a 2D or 3D mesh "
                     "(Hansen et al.'s finite-element elliptic method). Subcommands: "
                     "'ufl-smooth quality FILE', 'ufl-smooth gallery NAME -o FILE'.",
                     epilog="Exit status: 0 smoothed and written; 1 bad input or options; "
                     "2 not converged (no output written, see --keep-unconverged).")
    parser.add_argument("--version", action="version",
                        version=f"ufl-smooth {ufl_smooth.__version__}")
    parser.add_argument("input", type=pathlib.Path, help="input mesh (.msh or .xdmf)")
    parser.add_argument("-o", "--output", type=pathlib.Path,
                        help="output mesh (.msh, .xdmf or .bp, by suffix)")
    parser.add_argument("--in-place", action="store_true",
                        help="replace the input file (only when smoothing succeeded)")
    parser.add_argument("--keep-unconverged", action="store_true",
                        help="write an unconverged result as OUTPUT.unconverged.SUFFIX")
    parser.add_argument("--method", choices=METHODS, default="robust",
                        help="robust: untangle, the paper's method, polish, no worse than the "
                        "input; paper: the paper's method alone")
    parser.add_argument("--target", choices=TARGETS, default="auto")
    parser.add_argument("--polish", choices=POLISHES, default="global",
                        help="robust method: global polishes every node; local only a region "
                        "around the poor cells (faster on large grids, a lower worst cell)")
    parser.add_argument("--ghost", choices=GHOST_RULES, default="continuous",
                        help="ghost centre rule of boundary cells")
    parser.add_argument("--boundary", dest="ghost", choices=(*GHOST_RULES, "orthogonal"),
                        help=argparse.SUPPRESS)  # the old name of --ghost
    parser.add_argument("--delta", type=float, default=None,
                        help="ghost spacing for --ghost spacing")
    parser.add_argument("--solver", choices=SOLVERS, default="auto")
    parser.add_argument("--linear-solver", choices=LINEAR_SOLVERS, default="auto",
                        help="auto: MUMPS LU for small meshes, Krylov for large ones")
    parser.add_argument("--sliding", action="store_true",
                        help="boundary nodes slide along the boundary (corners and physical "
                             "group junctions stay)")
    parser.add_argument("--sliding-groups", type=_groups, metavar="TAGS",
                        help="slide only the nodes of these 1D physical groups (e.g. 3,4)")
    parser.add_argument("--rtol", type=float, default=1e-6)
    parser.add_argument("--max-it", type=int, default=50)
    parser.add_argument("--report", type=pathlib.Path, help="write a JSON report here")
    parser.add_argument("--plot", type=pathlib.Path,
                        help="draw the mesh before and after (PNG), coloured by quality, "
                        "with a close-up of the worst cells")
    parser.add_argument("--plot-size", type=_plot_size, metavar="WIDTHxHEIGHT",
                        help="size of the --plot picture in inches (default: by the domain's "
                        "aspect ratio)")
    parser.add_argument("--dpi", type=int, help="resolution of the --plot picture (default 120)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    return parser


def gallery_parser() -> argparse.ArgumentParser:
    """Options of ``ufl-smooth gallery NAME -o FILE.msh``."""
    from ufl_smooth.gallery import BUILDERS, CORPUS_3D

    parser = _Parser(prog="ufl-smooth gallery", description="Write a test grid as a mesh file.",
                     epilog=f"gmsh 3D meshes with physical groups (their size and order fixed, "
                     f"no --n or --order): {', '.join(CORPUS_3D)}.")
    parser.add_argument("name", choices=sorted({*BUILDERS, *CORPUS_3D}))
    parser.add_argument("-o", "--output", type=pathlib.Path, required=True,
                        help=f"output mesh ({', '.join(GALLERY_SUFFIXES)}, by suffix)")
    parser.add_argument("--n", type=int, default=None,
                        help="resolution (nodes per side for TFI grids; see the builder)")
    parser.add_argument("--order", type=int, choices=(1, 2), default=None,
                        help="element order (default 1)")
    return parser


def _progress(iteration: int, fnorm: float, nsf: float, inverted: int) -> None:
    if MPI.COMM_WORLD.rank == 0:
        print(f"it {iteration:3d}  |F| {fnorm:.3e}  NSF {nsf:.4f}  inverted {inverted}",
              file=sys.stderr, flush=True)


def _output_path(args) -> pathlib.Path:
    """The output file: a known suffix, in an existing folder, not the input (unless in place)."""
    from ufl_smooth.io import SUFFIXES

    if args.in_place:
        if args.output is not None and args.output.resolve() != args.input.resolve():
            raise CliError("--in-place writes to the input: do not give another -o")
        return args.input
    if args.output is None:
        raise CliError("the following arguments are required: -o/--output "
                       "(or --in-place)")
    if args.output.suffix not in SUFFIXES:
        raise CliError(f"{args.output}: unknown output format (use {', '.join(SUFFIXES)})")
    if not args.output.parent.is_dir():
        raise CliError(f"{args.output.parent}: output folder does not exist")
    if args.output.resolve() == args.input.resolve():
        raise CliError(f"{args.output}: refusing to overwrite the input (use --in-place)")
    return args.output


def _check_plot_options(args) -> None:
    """--plot in an existing folder; --plot-size and --dpi only with it, within limits."""
    if args.plot is None:
        if args.plot_size is not None or args.dpi is not None:
            raise CliError("--plot-size and --dpi set the --plot picture: give --plot FILE.png")
        return
    if args.plot.suffix.lower() != ".png":
        raise CliError(f"{args.plot}: --plot writes a PNG picture (use a .png name)")
    if not args.plot.parent.is_dir():
        raise CliError(f"{args.plot.parent}: output folder does not exist")
    if args.dpi is not None and not 10 <= args.dpi <= 1200:
        raise CliError(f"--dpi {args.dpi}: use 10 to 1200")
    if args.plot_size is not None and max(args.plot_size) * (args.dpi or 120) > MAX_PLOT_PIXELS:
        raise CliError(f"--plot-size {args.plot_size[0]:g}x{args.plot_size[1]:g} at "
                       f"{args.dpi or 120} dpi is over {MAX_PLOT_PIXELS} pixels a side")


def _check_mixed_options(args, output: pathlib.Path) -> None:
    """What mixed meshes do not have yet: other output formats than .msh."""
    if output.suffix != ".msh":
        raise CliError(f"{output}: mixed triangle/quadrilateral meshes are written as .msh only")


def _write_json(path: pathlib.Path, data: dict) -> None:
    from ufl_smooth.io import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=1))


def run_smooth(argv: list[str]) -> int:
    """Smooth INPUT into OUTPUT; return the exit status."""
    import ufl_smooth
    from ufl_smooth.io import on_rank_zero, read_mesh, write_mesh
    from ufl_smooth.smooth import failure_message

    args = smooth_parser().parse_args(argv)
    output = _output_path(args)
    if args.rtol <= 0 or args.max_it < 1:
        raise CliError("--rtol must be positive and --max-it at least 1")
    _check_plot_options(args)
    source = read_mesh(args.input)
    if hasattr(source.mesh, "parts"):  # a mixed triangle/quadrilateral mesh
        _check_mixed_options(args, output)
    with warnings.catch_warnings():  # the CLI reports a failure itself
        warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        result = ufl_smooth.smooth(
            source.mesh, method=args.method, target=args.target, ghost=args.ghost,
            delta=args.delta,
            solver=args.solver, linear_solver=args.linear_solver, rtol=args.rtol,
            max_it=args.max_it, monitor=None if args.quiet else _progress,
            sliding=args.sliding_groups or args.sliding,
            facet_tags=source.facet_tags, polish=args.polish,
        )
    if args.report is not None:
        on_rank_zero(MPI.COMM_WORLD, lambda: _write_json(args.report, result.report()))
    if args.plot is not None:
        from ufl_smooth.plot import before_after

        before_after(source.mesh, result.mesh, args.plot, colour=True,
                     titles=("input", "smoothed, NSF "
                             f"{result.quality_after['nsf'] / result.quality_before['nsf']:.4f}"),
                     size=args.plot_size, dpi=args.dpi or 120)
    if not result.converged:
        if args.keep_unconverged:
            kept = output.with_name(f"{output.stem}.unconverged{output.suffix}")
            write_mesh(source, result.mesh, kept)
        written = f"wrote {kept}" if args.keep_unconverged else "no output written"
        raise CliError(f"{failure_message(result)}; {written}", EXIT_UNCONVERGED)
    write_mesh(source, result.mesh, output)
    if not args.quiet and MPI.COMM_WORLD.rank == 0:
        after = result.quality_after
        print(f"done ({result.method}): {result.inverted_cells_before} -> 0 inverted cells, "
              f"worst shape {result.quality_before['worst_shape']:.4f} -> "
              f"{after['worst_shape']:.4f}, NSF {after['nsf'] / result.quality_before['nsf']:.4f}"
              f"; wrote {output}", file=sys.stderr)
    return 0


def run_quality(argv: list[str]) -> int:
    """Print the quality of a mesh file: NSF, inverted cells, angles, scaled Jacobian."""
    from ufl_smooth.coordinates import check_mesh, check_partition, coordinate_function
    from ufl_smooth.io import read_mesh
    from ufl_smooth.orientation import mesh_orientation
    from ufl_smooth.quality import SmoothnessFunctional, inverted_locations, summary, worst_cells

    parser = _Parser(prog="ufl-smooth quality", description="Mesh quality of a 2D or 3D mesh.",
                     epilog=f"Exit status: 0 no inverted cells; {EXIT_INVERTED} the mesh has "
                     f"inverted cells; {EXIT_INPUT} bad input or options.")
    parser.add_argument("input", type=pathlib.Path)
    parser.add_argument("--worst", type=int, default=5,
                        help="how many worst (and inverted) cells to list")
    args = parser.parse_args(argv)
    if args.worst < 0:
        raise CliError("ufl-smooth quality: --worst must be 0 or more")
    mesh = read_mesh(args.input).mesh
    if hasattr(mesh, "parts"):  # a mixed triangle/quadrilateral mesh
        from ufl_smooth.mixed_quality import print_quality

        return print_quality(args.input, mesh, args.worst)
    check_mesh(mesh)
    check_partition(mesh)
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X)
    figures = summary(X, orientation)
    smoothness = SmoothnessFunctional(X).value()
    equilateral = SmoothnessFunctional(X, equilateral=True).value()
    worst = worst_cells(X, orientation, args.worst)
    inverted = inverted_locations(X, orientation, args.worst)
    if MPI.COMM_WORLD.rank == 0:
        cells = mesh.topology.index_map(mesh.topology.dim).size_global
        angle = "angles" if mesh.topology.dim == 2 else "dihedral angles"
        print(f"{args.input}: {cells} {mesh.basix_cell().name} cells, degree "
              f"{mesh.geometry.cmaps[0].degree}")
        print(f"smoothness functional (Eq. 45): {smoothness:.6g} "
              f"(equilateral reference: {equilateral:.6g})")
        left_out = figures["inverted_cells"] - len(inverted)
        print(f"inverted cells: {figures['inverted_cells']}"
              + "".join(f"\n  inverted at {_point(p)}" for p in inverted)
              + (f"\n  ... and {left_out} more" if left_out > 0 else ""))
        print(f"{angle}: min {figures['min_angle_deg']:.2f} deg, "
              f"max {figures['max_angle_deg']:.2f} deg")
        print(f"scaled Jacobian: min {figures['min_scaled_jacobian']:.4f}; worst cells:")
        for value, *point in worst:
            print(f"  {value:8.4f} at {_point(point)}")
    return EXIT_INVERTED if figures["inverted_cells"] > 0 else 0


def _point(point) -> str:
    """A point (x, y) or (x, y, z) as text."""
    return "(" + ", ".join(f"{v:.6g}" for v in point) + ")"


def run_gallery(argv: list[str]) -> int:
    """Write a gallery grid as .msh (or .xdmf, .bp)."""
    from ufl_smooth.gallery import BUILDERS, CORPUS_3D, write_corpus_case
    from ufl_smooth.io import MshMesh, write_mesh, write_new_msh

    args = gallery_parser().parse_args(argv)
    output = args.output
    if output.suffix not in GALLERY_SUFFIXES:
        raise CliError(f"ufl-smooth gallery: {output}: unknown mesh format (use "
                       f"{', '.join(GALLERY_SUFFIXES)})")
    if not output.parent.is_dir():
        raise CliError(f"{output.parent}: output folder does not exist")
    if args.name in CORPUS_3D:
        if args.n is not None or args.order is not None:
            raise CliError(f"ufl-smooth gallery: {args.name} is a gmsh mesh of fixed size "
                           "and order: --n and --order do not apply")
        write_corpus_case(args.name, output)
        return 0
    kwargs = {"order": args.order or 1} | ({} if args.n is None else {"n": args.n})
    mesh = BUILDERS[args.name](**kwargs)
    if output.suffix == ".msh":
        write_new_msh(mesh, output)
    else:
        write_mesh(MshMesh(mesh, None, output), mesh, output)
    return 0


COMMANDS = {"quality": run_quality, "gallery": run_gallery}


def _unknown_command(word: str) -> str | None:
    """The error for a first argument that is a bare word but no subcommand nor existing file.

    A bare word (no suffix, no folder) cannot be an input mesh: the suffix names the format.
    """
    if word in COMMANDS or not re.fullmatch(r"[A-Za-z][A-Za-z_-]*", word):
        return None
    if pathlib.Path(word).exists():
        return None
    close = difflib.get_close_matches(word, COMMANDS, n=1, cutoff=0.6)
    if close:
        return f"unknown command '{word}' (did you mean '{close[0]}'?)"
    return (f"unknown command '{word}' (commands: {', '.join(COMMANDS)}; or give an input "
            "mesh, .msh or .xdmf)")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        if argv and argv[0] in COMMANDS:
            return COMMANDS[argv[0]](argv[1:])
        if argv and (unknown := _unknown_command(argv[0])) is not None:
            raise CliError(unknown)
        return run_smooth(argv)
    except _Exit as done:
        return done.status
    except CliError as error:
        status, message = error.code, str(error)
    except (ValueError, FileNotFoundError, PermissionError, OSError) as error:
        status, message = EXIT_INPUT, str(error)
    if MPI.COMM_WORLD.rank == 0:
        print(f"ufl-smooth: error: {message}", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
