"""The Newton Jacobian J = K + B M (Section 6) without storing B M.

B = dF/dT (rows: node dofs, columns: target entries) and M = dT/dX (the target map) are
stored anyway; their product C = B M is the largest matrix of a run (41 nonzeros per row on
Q1 against K's 18) and PETSc keeps the product's work structures beside it. Where J is only
multiplied (GMRES with :class:`~ufl_smooth.preconditioner.PicardSquared`, which never
factors it above ``DIRECT_MAX_UNKNOWNS``), :class:`ChainRuleOperator` applies
J v = K v + B (M v) instead. The preconditioner's scaling needs diag(J) = diag(K) +
diag(B M), with diag(B M)_i = sum_k B_ik M_ki: the M_ki at B's nonzero positions are taken
from M's transpose once (M is constant) and kept as one array beside B's values.
"""

import numpy as np
from petsc4py import PETSc


def aligned_transpose(B: PETSc.Mat, M: PETSc.Mat) -> np.ndarray:
    """M_ki at each of B's owned nonzeros (i, k), in B's CSR order (0 where M has none).

    M's transpose is added into a zero copy of B's pattern that refuses new nonzeros, so
    PETSc drops the entries outside it (a C loop; a numpy key search took 3 to 4 times as long
    at 1e5 cells, same values).
    """
    # rows: the node dofs, laid out as B's rows (a new Mat: without one petsc4py transposes M
    # in place)
    MT = M.transpose(PETSc.Mat())
    W = B.duplicate(copy=False)
    try:
        W.setOption(PETSc.Mat.Option.NEW_NONZERO_LOCATIONS, False)
        W.axpy(1.0, MT, PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)
        _, _, aligned = W.getValuesCSR()
    finally:
        MT.destroy()
        W.destroy()
    return aligned


def row_sums(indptr: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The sum of each CSR row's values (0 for an empty row)."""
    sums = np.zeros(len(indptr) - 1)
    starts = indptr[:-1][indptr[:-1] < indptr[1:]]  # an empty row would take the next's
    if len(starts):
        sums[indptr[:-1] < indptr[1:]] = np.add.reduceat(values, starts)
    return sums


class ChainRuleOperator:
    """PETSc python Mat context: J v = K v + B (M v) in a Newton step, K v in a Picard step.

    ``newton`` is set by the Jacobian callback before each solve; B and K are assembled in
    place there. Create the Mat with :func:`chain_rule_operator`.
    """

    def __init__(self, K: PETSc.Mat, B: PETSc.Mat, M: PETSc.Mat):
        self.K, self.B, self.M = K, B, M
        self.newton = True
        self._t = M.createVecLeft()
        self._m_at_b = aligned_transpose(B, M)

    def mult(self, mat: PETSc.Mat, x: PETSc.Vec, y: PETSc.Vec) -> None:  # noqa: D102
        self.K.mult(x, y)
        if self.newton:
            self.M.mult(x, self._t)
            self.B.multAdd(self._t, y, y)

    def multTranspose(self, mat: PETSc.Mat, x: PETSc.Vec, y: PETSc.Vec) -> None:  # noqa: D102, N802
        self.K.multTranspose(x, y)
        if self.newton:
            t = self.B.createVecRight()
            try:
                self.B.multTranspose(x, t)
                self.M.multTransposeAdd(t, y, y)
            finally:
                t.destroy()

    def getDiagonal(self, mat: PETSc.Mat, d: PETSc.Vec) -> None:  # noqa: D102, N802
        self.K.getDiagonal(d)
        if self.newton:
            indptr, _, values = self.B.getValuesCSR()  # a copy: multiplied in place
            values *= self._m_at_b
            d.array[:] += row_sums(indptr, values)

    def destroy(self, mat: PETSc.Mat) -> None:  # noqa: D102
        self._t.destroy()


def chain_rule_operator(K: PETSc.Mat, B: PETSc.Mat, M: PETSc.Mat) -> PETSc.Mat:
    """The Mat of a :class:`ChainRuleOperator` (K's sizes and block size)."""
    J = PETSc.Mat().createPython(K.getSizes(), ChainRuleOperator(K, B, M), comm=K.comm)
    J.setBlockSize(K.getBlockSize())
    J.setUp()
    return J
