"""
The one rule for a symmetric positive-definite covariance matrix.

Mission validation (a target's ``prior_cov``) and the Kalman filter
(:func:`activeloc_ros.estimation.kalman.check_cov`) both call :func:`symmetrized_spd`, so a
prior that a mission file accepts is one the filter accepts, and each side words its own
error message from the exception's attributes.
"""

import numpy as np

#: Largest accepted ``|A - A^T|`` entry, relative to the largest ``|entry|``.
SYMMETRY_RTOL = 1e-9


class NotSymmetricError(ValueError):
    """The matrix is not symmetric within the tolerance; ``matrix`` is the input."""

    def __init__(self, matrix: np.ndarray):
        self.matrix = matrix
        super().__init__(f'not symmetric: {matrix.tolist()}')


class NotPositiveDefiniteError(ValueError):
    """The symmetrized ``matrix`` is not positive definite; ``eigenvalues`` ascending."""

    def __init__(self, matrix: np.ndarray, eigenvalues: np.ndarray):
        self.matrix = matrix
        self.eigenvalues = eigenvalues
        super().__init__(f'not positive definite: eigenvalues {eigenvalues.tolist()}')


def is_positive_definite(matrix: np.ndarray) -> bool:
    """
    Return True if the symmetric `matrix` is finite and counts as positive definite.

    All three tests must pass. The Cholesky factorisation alone passes matrices whose 2x2
    determinant, in the closed form the solver uses (``fuse_cov``), underflows to 0 or
    overflows to nan; the closed-form determinant and the eigenvalues alone pass
    ill-conditioned matrices whose Cholesky factorisation, which the filters use, fails.
    """
    matrix = np.asarray(matrix, dtype=float)
    if not np.all(np.isfinite(matrix)):
        return False
    return _positive_definite(matrix, np.linalg.eigvalsh(matrix))


def symmetrized_spd(matrix, sym_tol: float = SYMMETRY_RTOL) -> np.ndarray:
    """
    Return ``(A + A^T) / 2`` of the finite square `matrix` A if it is symmetric and PD.

    :param sym_tol: A is symmetric when every ``|A - A^T|`` entry is at most
        ``sym_tol * max|entry|``.
    :raises NotSymmetricError: if it is not symmetric within `sym_tol`.
    :raises NotPositiveDefiniteError: if the symmetrized matrix fails
        :func:`is_positive_definite`.
    """
    arr = np.asarray(matrix, dtype=float)
    scale = float(np.max(np.abs(arr)))
    if float(np.max(np.abs(arr - arr.T))) > sym_tol * scale:
        raise NotSymmetricError(arr)
    sym = 0.5 * (arr + arr.T)
    eigenvalues = np.linalg.eigvalsh(sym)
    if not _positive_definite(sym, eigenvalues):
        raise NotPositiveDefiniteError(sym, eigenvalues)
    return sym


def _positive_definite(sym: np.ndarray, eigenvalues: np.ndarray) -> bool:
    # Written as `not (x > 0)` so that a nan fails.
    if not eigenvalues[0] > 0:
        return False
    if sym.shape == (2, 2):
        with np.errstate(over='ignore', invalid='ignore'):
            det = sym[0, 0] * sym[1, 1] - sym[0, 1] ** 2
        if not (sym[0, 0] > 0 and det > 0):
            return False
    try:
        np.linalg.cholesky(sym)
    except np.linalg.LinAlgError:
        return False
    return True
