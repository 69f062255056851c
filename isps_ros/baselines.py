"""Generalized minimum-variance unbiased baselines (Section 4 of Tang and Abbeel 2010).

For samples x_i ~ Q with importance weights w_i = P_theta(x_i)/Q(x_i) and scores
g_i = grad_theta log P_theta(x_i), the estimator

    (1/N) sum_i w_i (h(x_i) - b^T g_i)

of E_P[h] is unbiased for any constant b, because E_Q[w g] = E_P[g] = 0.  Its
variance is smallest for (eq. 4.2, sample form eq. 5.2)

    b = E_Q[w^2 g g^T]^{-1} E_Q[w^2 g h].

With weighted (self-normalised) importance sampling, the estimate is a ratio, and
by the delta method its variance is that of w (h - U), not of w h.  The baseline
is therefore fitted on the centred quantity,

    b = E_Q[w^2 g g^T]^{-1} E_Q[w^2 g (h - h_bar)],   h_bar = sum_i w_i h_i / sum_i w_i,

at every level and in every fold (h_bar of the samples the baseline is fitted on;
``centre=True``, what the estimators use with weighted IS).
This keeps the estimate equivariant: adding c to every h moves it by exactly c, and
scaling h scales it; fitted on the uncentred h, b changed with c and so did the
estimate (by c b^T mean(w g), large where mean(w g) is far from 0, i.e. far from the
data).  For a fixed centre the correction still has expectation zero, so nothing
else about the estimator changes.

* **vector** baseline: h is a scalar (the return R), b has shape (n,);
* **matrix** baseline: h is a vector (e.g. the per-step rewards of eq. 3.2), and each
  entry gets its own baseline vector, stacked into a matrix;
* **recursive** baselines: the numerator E_Q[w^2 g h] = E_P[w g h] is itself an
  expectation, estimated here with a baseline of its own (depth 2), whose numerator
  may get one too (depth 3), and so on.  Each level adds a dimension of n to the
  baseline tensor.

Estimating b from the same samples as the estimate biases it slightly (footnote 2);
``folds > 1`` splits the data: the baseline applied to fold k is fitted on the
other folds only, which keeps the estimate unbiased.

Array convention: a leading batch axis ``B`` (thetas, or thetas x time steps),
then trials ``N``, then the parameter axis ``n`` for scores and a flattened value
axis ``E`` for h.

This module never imports rclpy.
"""
from __future__ import annotations

import numpy as np


def min_variance_baseline(w: np.ndarray, g: np.ndarray, numerator: np.ndarray, ridge=0.0) -> np.ndarray:
    """Solve b = (E[w^2 g g^T] + ridge)^{-1} numerator  (eq. 4.2).

    Parameters
    ----------
    w : ndarray, shape (B, N)
        Importance weights (any common scale: it cancels).
    g : ndarray, shape (B, N, n)
        Scores grad log P(x_i; theta).
    numerator : ndarray, shape (B, n, E)
        The estimate of E_Q[w^2 g h].
    ridge : float or ndarray of shape (B,)
        Added to the diagonal, relative to the mean diagonal of the matrix.

    Returns
    -------
    b : ndarray, shape (B, n, E)
    """
    return _solve(_gram(w[..., None] * g), numerator, ridge)


def _solve(A: np.ndarray, numerator: np.ndarray, ridge) -> np.ndarray:
    """(A + ridge * mean diag(A) * I)^{-1} numerator, batched; pseudo-inverse if singular.

    ``ridge`` is a scalar or one value per batch row, shape (B,).
    """
    n = A.shape[-1]
    scale = np.trace(A, axis1=1, axis2=2) / n
    tiny = np.finfo(float).tiny ** 0.5
    A = A + (np.asarray(ridge) * scale + tiny)[:, None, None] * np.eye(n)
    try:
        return np.linalg.solve(A, numerator)
    except np.linalg.LinAlgError:
        return np.matmul(np.linalg.pinv(A), numerator)


def baselined_mean(
    w: np.ndarray,
    g: np.ndarray,
    h: np.ndarray,
    depth: int = 1,
    ridge: float = 1e-3,
    folds: int = 1,
    overwrite_g: bool = False,
    shrinkage: float = 0.0,
    centre: bool = True,
) -> np.ndarray:
    """(1/N) sum_i w_i (h_i - b^T g_i) with a minimum-variance baseline of ``depth`` levels.

    Parameters
    ----------
    w : ndarray, shape (B, N)
        Importance weights (mean-1 normalised for weighted IS, raw for plain IS).
    g : ndarray, shape (B, N, n)
        Scores grad log P(x_i; theta).
    h : ndarray, shape (B, N, E)
        The quantities whose expectation is estimated (E entries each).
    depth : int
        0: no baseline (the plain weighted mean); 1: eq. 4.2 (vector baseline for
        E = 1, matrix for E > 1 or when the caller batches entries); d >= 2: the
        numerator of eq. 4.2 estimated by ``baselined_mean(..., depth=d-1)``.
    ridge : float or ndarray of shape (B,)
        Relative ridge regulariser of each solve (see :func:`data_matched_ridge`).
    folds : int
        Data splitting (footnote 2): fold k = samples i with i % folds == k gets a
        baseline fitted on the other folds.  1 = no splitting.
    overwrite_g : bool
        Allow ``g`` to be overwritten (saves one array of g's size at depth 1).
    shrinkage : float
        Data-matched ridge (:func:`data_matched_ridge`), computed from the weights of
        the samples each baseline is fitted on (the training folds when splitting).
    centre : bool
        Fit every baseline on h - h_bar (h_bar the weighted mean of the samples it is
        fitted on): the minimum-variance baseline of the self-normalised (weighted IS)
        estimate, which makes the estimate shift-equivariant.  False: eq. 4.2 on the
        raw h, the minimum-variance baseline of plain IS (eq. 2.2), which is not
        shift-equivariant to begin with.

    Returns
    -------
    ndarray, shape (B, E)
    """
    B, N = w.shape
    if depth == 0:
        return np.matmul(w[:, None, :], h)[:, 0, :] / N
    folds = min(folds, N)  # a tiny memory is not split (each fold needs a sample)
    n = g.shape[-1]
    # every level of the baseline needs only w g; unsplit, it may replace g
    wg = np.multiply(g, w[..., None], out=g if overwrite_g and folds == 1 else None)
    if folds == 1:
        r = data_matched_ridge(w, n, ridge, shrinkage) if shrinkage else ridge
        return _corrected_mean(w, wg, h, depth, _gram(wg), r, centre)
    fold = np.arange(N) % folds
    out = np.zeros((B, h.shape[-1]))
    for k in range(folds):
        train = fold != k
        wt, wgt = w[:, train], wg[:, train]
        r = data_matched_ridge(wt, n, ridge, shrinkage) if shrinkage else ridge  # training fold only
        b, _ = _baseline(wt, wgt, h[:, train], depth, _gram(wgt), r, centre)
        test = ~train
        corrected = h[:, test] - np.matmul(g[:, test], b)
        out += np.matmul(w[:, None, test], corrected)[:, 0, :]
    return out / N


def data_matched_ridge(w: np.ndarray, n: int, ridge: float, shrinkage: float) -> np.ndarray:
    """Relative ridge ``ridge + shrinkage * n / ESS2`` for each batch row, shape (B,).

    ESS2 = (sum w^2)^2 / sum w^4 is the effective sample size of the weights w^2
    that the baseline regression of eq. 4.2 puts on the samples.  Section 4: "these
    baselines can be regularized to match the amount of available data".  With n
    coefficients fitted from about ESS2 effective samples, an unregularised fit
    explains noise (an estimate of a return of at most 0 came out positive on
    cartpole); the n / ESS2 term shrinks b toward 0 when data are scarce and
    vanishes as they accumulate.

    Parameters
    ----------
    w : ndarray, shape (B, N)
        Weights (any scale).
    n : int
        Number of baseline coefficients per entry (policy parameters).
    """
    top = np.max(w, axis=-1, keepdims=True)
    ok = np.isfinite(top[..., 0]) & (top[..., 0] > 0)
    w = np.where(ok[..., None], w / np.where(ok[..., None], top, 1.0), 1.0)
    w2 = w * w
    ess2 = np.where(ok, np.sum(w2, axis=-1) ** 2 / np.sum(w2 * w2, axis=-1), 1.0)  # no usable weight: 1 sample
    return ridge + shrinkage * n / ess2


def _gram(wg: np.ndarray) -> np.ndarray:
    """E_Q[w^2 g g^T] from w g of shape (B, N, n); shape (B, n, n).  Shared by every level."""
    return np.matmul(wg.transpose(0, 2, 1), wg) / wg.shape[1]


def _baseline(w, wg, h, depth, A, r, centre):
    """The baseline b of eq. 4.2 and sum_i w_i g_i, shapes (B, n, E) and (B, n).

    b = (A + ridge)^{-1} E_Q[w^2 g (h - h_bar)] (h_bar = 0 unless ``centre``), its
    numerator estimated with ``depth - 1`` levels of baseline.  All levels regress on the same scores with the same weights,
    so they share the matrix ``A`` (:func:`_gram`) and the relative ridge ``r``.
    """
    B, N, E = h.shape
    rhs = np.empty((B, N, E + 1))  # one product gives sum w^2 g (h - h_bar) (E columns) and sum w g
    if centre:  # h_bar: the baseline-free weighted estimate of these samples
        np.subtract(h, _weighted_mean(w, h)[:, None, :], out=rhs[..., :E])
    else:
        rhs[..., :E] = h
    if depth > 1:
        centred = rhs[..., :E].copy()
    rhs[..., :E] *= w[..., None]
    rhs[..., E] = 1.0
    both = np.matmul(wg.transpose(0, 2, 1), rhs)
    if depth == 1:
        numerator = both[..., :E] / N
    else:  # f_i = w_i g_i (h_i - h_bar)^T, so that E_Q[w^2 g (h - h_bar)] = E_Q[w f], itself baselined
        n = wg.shape[-1]
        f = (wg[..., :, None] * centred[..., None, :]).reshape(B, N, n * E)
        numerator = _corrected_mean(w, wg, f, depth - 1, A, r, centre).reshape(B, n, E)
    return _solve(A, numerator, r), both[..., E]


def _weighted_mean(w: np.ndarray, h: np.ndarray) -> np.ndarray:
    """sum_i w_i h_i / sum_i w_i, shape (B, E); 0 where every weight is 0."""
    total = np.sum(w, axis=1)
    mean = np.matmul(w[:, None, :], h)[:, 0, :]
    ok = total > 0
    return np.where(ok[:, None], mean / np.where(ok, total, 1.0)[:, None], 0.0)


def _corrected_mean(w, wg, h, depth, A, r, centre):
    """(1/N) sum_i w_i (h_i - b^T g_i) with a ``depth``-level baseline; shape (B, E)."""
    b, sum_wg = _baseline(w, wg, h, depth, A, r, centre)
    # mean_i w_i (h_i - b^T g_i) = mean(w h) - b^T mean(w g)
    return (np.matmul(w[:, None, :], h)[:, 0, :] - np.matmul(sum_wg[:, None, :], b)[:, 0, :]) / w.shape[1]
