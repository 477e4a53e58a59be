"""The Newton Jacobian J = K + B M (Section 6) without storing B M.

B = dF/dT (rows: node dofs, columns: target entries) and M = dT/dX (the target map) are
stored anyway; their product C = B M is the largest matrix of a run (41 nonzeros per row on
Q1 against K's 18) and PETSc keeps the product's work structures beside it. Where J is only
multiplied (GMRES with :class:`~ufl_smooth.preconditioner.PicardSquared`),
:class:`ChainRuleOperator` applies J v = K v + B (M v) instead; the PC forms B M + K
(:meth:`ChainRuleOperator.stored`) only at the Newton steps where it factors J (at most
``DIRECT_MAX_UNKNOWNS`` rows, every ``LU_LAG`` steps after a slow solve). The
preconditioner's scaling needs diag(J) = diag(K) + diag(B M), with diag(B M)_i =
sum_k B_ik M_ki: the M_ki at B's nonzero positions are taken from M's transpose once (M is
constant) and kept as one array beside B's values.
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


def chain_rule_matrix(B: PETSc.Mat, M: PETSc.Mat, K: PETSc.Mat) -> PETSc.Mat:
    """C = B M, the storage of the Jacobian J = C + K.

    The target map M couples every cell's T to the cell's own nodes (explicit zeros where the
    rule does not), so C's pattern contains K's and J is assembled in C without a union copy.
    Checked here: C refuses new nonzeros, so adding K fails if the invariant is broken.
    """
    C = B.matMult(M)
    C.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
    try:  # (with 0.0 PETSc skips the addition; C's values are overwritten at every Jacobian)
        C.axpy(1.0, K, PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)
    except PETSc.Error:
        C.destroy()
        raise RuntimeError("the target map's pattern does not cover the Picard matrix's "
                           "(target.py's own-cell entries are missing)") from None
    return C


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
            indptr, indices, values = self.B.getValuesCSR()  # copies: multiplied in place
            del indices
            values *= self._m_at_b
            d.array[:] += row_sums(indptr, values)

    def stored(self, C: PETSc.Mat | None = None) -> PETSc.Mat:
        """J = B M + K stored (for a factorisation): a new matrix, or into C's storage."""
        if C is None:
            return chain_rule_matrix(self.B, self.M, self.K)
        self.B.matMult(self.M, result=C)
        C.axpy(1.0, self.K, PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)
        return C

    def destroy(self, mat: PETSc.Mat) -> None:  # noqa: D102
        self._t.destroy()


def chain_rule_operator(K: PETSc.Mat, B: PETSc.Mat, M: PETSc.Mat) -> PETSc.Mat:
    """The Mat of a :class:`ChainRuleOperator` (K's sizes and block size)."""
    J = PETSc.Mat().createPython(K.getSizes(), ChainRuleOperator(K, B, M), comm=K.comm)
    J.setBlockSize(K.getBlockSize())
    J.setUp()
    return J
