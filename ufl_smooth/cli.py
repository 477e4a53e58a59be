"""The ``ufl-smooth`` command: smooth a gmsh .msh file, or build a gallery grid.

Errors end with one line on stderr and a non-zero exit: 1 for bad input or options, 2 for a
run that did not converge (no output mesh is written then).
"""

import argparse
import json
import pathlib
import sys

from mpi4py import MPI

EXIT_INPUT, EXIT_UNCONVERGED = 1, 2


class CliError(Exception):
    """A user-facing error: printed as one line, exit status ``code``."""

    def __init__(self, message: str, code: int = EXIT_INPUT):
        super().__init__(message)
        self.code = code


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise CliError(f"{self.prog}: {message}")


def smooth_parser() -> argparse.ArgumentParser:
    """Options of ``ufl-smooth INPUT.msh -o OUTPUT.msh``."""
    from ufl_smooth.smooth import SOLVERS
    from ufl_smooth.target import BOUNDARY_RULES, TARGETS

    parser = _Parser(prog="ufl-smooth", description="Smooth and untangle a 2D gmsh mesh "
                     "(Hansen et al.'s finite-element elliptic method).")
    parser.add_argument("input", type=pathlib.Path, help="input mesh (.msh)")
    parser.add_argument("-o", "--output", type=pathlib.Path, required=True,
                        help="output mesh (.msh)")
    parser.add_argument("--target", choices=TARGETS, default="auto")
    parser.add_argument("--boundary", choices=BOUNDARY_RULES, default="continuous")
    parser.add_argument("--delta", type=float, default=None,
                        help="ghost spacing for --boundary spacing")
    parser.add_argument("--solver", choices=SOLVERS, default="auto")
    parser.add_argument("--rtol", type=float, default=1e-6)
    parser.add_argument("--max-it", type=int, default=50)
    parser.add_argument("--report", type=pathlib.Path, help="write a JSON report here")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    return parser


def gallery_parser() -> argparse.ArgumentParser:
    """Options of ``ufl-smooth gallery NAME -o FILE.msh``."""
    from ufl_smooth.gallery import BUILDERS

    parser = _Parser(prog="ufl-smooth gallery", description="Write a test grid as .msh.")
    parser.add_argument("name", choices=sorted(BUILDERS))
    parser.add_argument("-o", "--output", type=pathlib.Path, required=True)
    parser.add_argument("--n", type=int, default=None,
                        help="resolution (nodes per side for TFI grids; see the builder)")
    parser.add_argument("--order", type=int, choices=(1, 2), default=1, help="element order")
    return parser


def _progress(iteration: int, fnorm: float, nsf: float, inverted: int) -> None:
    if MPI.COMM_WORLD.rank == 0:
        print(f"it {iteration:3d}  |F| {fnorm:.3e}  NSF {nsf:.4f}  inverted {inverted}",
              file=sys.stderr, flush=True)


def run_smooth(argv: list[str]) -> int:
    """Smooth INPUT into OUTPUT; return the exit status."""
    import ufl_smooth
    from ufl_smooth.io import atomic_path, read_msh, write_msh

    args = smooth_parser().parse_args(argv)
    if args.output.suffix != ".msh":
        raise CliError(f"{args.output}: the output must be a .msh file")
    if not args.output.parent.is_dir():
        raise CliError(f"{args.output.parent}: output folder does not exist")
    if args.output.resolve() == args.input.resolve():
        raise CliError(f"{args.output}: refusing to overwrite the input")
    if args.rtol <= 0 or args.max_it < 1:
        raise CliError("--rtol must be positive and --max-it at least 1")
    source = read_msh(args.input)
    result = ufl_smooth.smooth(
        source.mesh, target=args.target, boundary=args.boundary, delta=args.delta,
        solver=args.solver, rtol=args.rtol, max_it=args.max_it,
        monitor=None if args.quiet else _progress,
    )
    report = result.report()
    if args.report is not None and MPI.COMM_WORLD.rank == 0:
        with atomic_path(args.report) as tmp:
            tmp.write_text(json.dumps(report, indent=1))
    if not result.converged:
        last = result.residual_history[-1] / result.residual_history[0]
        why = (f"{result.inverted_cells_after} inverted cells remain"
               if result.reason > 0 else f"SNES reason {result.reason}")
        raise CliError(f"not converged after {result.iterations} iterations ({why}, "
                       f"|F|/|F0| = {last:.2e}); no output written", EXIT_UNCONVERGED)
    write_msh(source, result.mesh, args.output)
    if not args.quiet and MPI.COMM_WORLD.rank == 0:
        print(f"converged in {result.iterations} iterations, NSF {result.nsf_history[-1]:.4f}, "
              f"wrote {args.output}", file=sys.stderr)
    return 0


def run_gallery(argv: list[str]) -> int:
    """Write a gallery grid as .msh."""
    from ufl_smooth.gallery import BUILDERS
    from ufl_smooth.io import write_new_msh

    args = gallery_parser().parse_args(argv)
    kwargs = {"order": args.order} | ({} if args.n is None else {"n": args.n})
    write_new_msh(BUILDERS[args.name](**kwargs), args.output)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        if argv and argv[0] == "gallery":
            return run_gallery(argv[1:])
        return run_smooth(argv)
    except CliError as error:
        status, message = error.code, str(error)
    except (ValueError, FileNotFoundError, PermissionError, OSError) as error:
        status, message = EXIT_INPUT, str(error)
    if MPI.COMM_WORLD.rank == 0:
        print(f"ufl-smooth: error: {message}", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
