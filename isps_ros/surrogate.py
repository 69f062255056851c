"""A small Gaussian-process surrogate over policies and its expected improvement (numpy/scipy only).

``isps`` uses it where the importance-sampled region is exhausted: the memory's policies
are its inputs and their mean returns its targets, so it sees further than the
likelihood ratios, which vanish away from the data (Wilson, Fern and Tadepalli, JMLR
2014, use a kernel over policies in the same role).

Model: inputs scaled to the unit box, targets standardised; a Matern-5/2 kernel with one
length scale per parameter (ARD), a signal variance and a noise variance that is
floored at each policy's own standard error of the mean (heteroscedastic: a policy
with more trials is trusted more).  Hyperparameters maximise the log marginal
likelihood (L-BFGS-B from the default and from random starts).  Expected improvement
(Jones et al. 1998) is maximised over random points of the box, the best polished by
L-BFGS-B.

This module never imports rclpy.
"""
from __future__ import annotations

import numpy as np
from scipy import linalg, optimize, special
from scipy.linalg import lapack

_SQRT5 = np.sqrt(5.0)
_SQRT2PI = np.sqrt(2 * np.pi)


def _gaussian_ei(imp: np.ndarray, s: np.ndarray) -> np.ndarray:
    """E[(f - c)^+] for f ~ N(m, s^2) from imp = m - c and s (any units, shapes broadcast)."""
    zz = imp / s  # Phi and phi as scipy.stats.norm computes them, without its per-call overhead
    return imp * special.ndtr(zz) + s * (np.exp(-zz ** 2 / 2.0) / _SQRT2PI)


def search_box(box_scale: float, testbed: str | None, theta0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (low, high) corners of a global search box, each of shape (n,).

    The testbed's Section-7 pool box (:data:`isps_ros.testbeds.pool.POOL_BOXES`) widened
    ``box_scale`` times about its centre; for a testbed without a pool box,
    ``theta0 +- box_scale * max(1, |theta0|)``.
    """
    theta0 = np.asarray(theta0, dtype=float)
    from isps_ros.testbeds.pool import POOL_BOXES

    if testbed in POOL_BOXES:
        lo, hi = (np.array(b, dtype=float) for b in POOL_BOXES[testbed])
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        return centre - box_scale * half, centre + box_scale * half
    half = box_scale * np.maximum(1.0, np.abs(theta0))
    return theta0 - half, theta0 + half


def matern52(a: np.ndarray, b: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """k(a, b) / signal variance for inputs of shapes (P, n) and (Q, n); shape (P, Q)."""
    return _matern52_of_differences(a[:, None, :] - b[None, :, :], lengths)


def _matern52_of_differences(diff: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """:func:`matern52` from the differences a[:, None] - b[None] (P, Q, n): the likelihood's loop reuses them."""
    d = np.sqrt(np.maximum(np.sum((diff / lengths) ** 2, axis=-1), 0.0))
    return (1.0 + _SQRT5 * d + 5.0 / 3.0 * d * d) * np.exp(-_SQRT5 * d)


def _kernel_matrix(diff: np.ndarray, lengths: np.ndarray, signal: float, diagonal: np.ndarray) -> np.ndarray:
    """K = signal * k(X, X) + diag(diagonal), shape (J, J), from the inputs' differences (J, J, n).

    The same numbers as ``signal * matern52(X, X, lengths) + np.diag(diagonal)``: the off-diagonal
    terms gain +0.0, so the diagonal is added in place.
    """
    K = signal * _matern52_of_differences(diff, lengths)
    K[np.diag_indices(len(K))] += diagonal
    return K


def _cholesky_lower(K: np.ndarray) -> np.ndarray | None:
    """The lower Cholesky factor of K (J, J) in LAPACK's layout, as ``linalg.cho_factor(K, lower=True)[0]``
    computes it (the same ``potrf`` call), or None where K is not positive definite.

    The wrappers' checks and copies cost more than a 50 x 50 factorisation, and the hyperparameter
    fit factorises thousands of times; the caller checks that K is finite.
    """
    c, info = lapack.dpotrf(K, lower=1, clean=0)
    return None if info > 0 else c


def _cho_solve_lower(c: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with K x = b, b of shape (J,) or (J, m) and x of b's shape, from :func:`_cholesky_lower`'s factor c (J, J):
    ``linalg.cho_solve((c, True), b)`` without its checks (the same ``potrs`` call)."""
    return lapack.dpotrs(c, b, lower=1)[0]


class PolicyGP:
    """GP regression of mean returns on theta within a box.

    Parameters
    ----------
    low, high : ndarray, shape (n,)
        The box.
    """

    def __init__(self, low: np.ndarray, high: np.ndarray):
        self.low = np.asarray(low, dtype=float)
        self.high = np.asarray(high, dtype=float)

    def _unit(self, theta: np.ndarray) -> np.ndarray:
        return (np.atleast_2d(theta) - self.low) / (self.high - self.low)

    def fit(self, thetas: np.ndarray, means: np.ndarray, sems: np.ndarray, rng: np.random.Generator,
            plugin: bool = False, upper: float | None = None) -> "PolicyGP":
        """Fit to policies ``thetas`` (J, n) with mean returns (J,) and their standard errors (J,).

        The expected improvement is over the best observed mean, or with ``plugin`` over the best
        posterior mean at the observed policies (plug-in EI for noisy observations; Picheny et al. 2013).
        With ``upper``, a known upper bound on the return, it is the expected improvement of
        min(f, upper): EI(best) - EI(upper), so no theta is expected to improve beyond the bound.
        """
        X = self._unit(thetas)
        y = np.asarray(means, dtype=float)
        self.mu, self.sd = float(np.mean(y)), float(np.std(y)) or 1.0
        z = (y - self.mu) / self.sd
        floor = (np.asarray(sems, dtype=float) / self.sd) ** 2
        n = X.shape[1]
        diff = X[:, None, :] - X[None, :, :]

        def nll(p):
            lengths, signal, noise = np.exp(p[:n]), np.exp(p[n]), np.exp(p[n + 1])
            K = _kernel_matrix(diff, lengths, signal, noise + floor + 1e-8)
            if not np.all(np.isfinite(K)):
                raise ValueError("GP likelihood: the kernel matrix is not finite")
            c = _cholesky_lower(K)
            if c is None:
                return 1e25
            alpha = _cho_solve_lower(c, z)
            return 0.5 * z @ alpha + np.sum(np.log(np.diag(c)))

        bounds = [(np.log(1e-2), np.log(1e1))] * n + [(np.log(1e-2), np.log(1e2)), (np.log(1e-6), np.log(1.0))]
        starts = [np.r_[np.full(n, np.log(0.3)), 0.0, np.log(0.05)]]
        starts += [np.array([rng.uniform(lo, hi) for lo, hi in bounds]) for _ in range(2)]
        best = min((optimize.minimize(nll, s, method="L-BFGS-B", bounds=bounds) for s in starts),
                   key=lambda r: r.fun)
        p = best.x
        self.lengths, self.signal, self.noise = np.exp(p[:n]), float(np.exp(p[n])), float(np.exp(p[n + 1]))
        self.X = X
        K = _kernel_matrix(diff, self.lengths, self.signal, self.noise + floor + 1e-8)
        self._chol = linalg.cho_factor(K, lower=True)[0]  # the checked wrapper: raises where K is not finite
        self._alpha = _cho_solve_lower(self._chol, z)
        self.best = float(np.max(self.signal * matern52(X, X, self.lengths) @ self._alpha if plugin else z))
        self.upper = None if upper is None else (float(upper) - self.mu) / self.sd
        return self

    def predict(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and standard deviation of the (noise-free) mean return, shapes (K,)."""
        Xs = self._unit(theta)
        ks = self.signal * matern52(Xs, self.X, self.lengths)
        if not np.all(np.isfinite(ks)):
            raise ValueError(f"PolicyGP.predict: the kernel at theta is not finite (theta {theta!r})")
        mean = ks @ self._alpha
        v = _cho_solve_lower(self._chol, ks.T)
        var = np.maximum(self.signal - np.sum(ks * v.T, axis=1), 1e-12)
        return self.mu + self.sd * mean, self.sd * np.sqrt(var)

    def expected_improvement(self, theta: np.ndarray, xi: float = 0.01) -> np.ndarray:
        """Expected improvement over the best observed mean return (minus ``xi`` in standardised units), shape (K,)."""
        return self._ei(*self.predict(theta), xi)

    def _ei(self, m: np.ndarray, s: np.ndarray, xi: float) -> np.ndarray:
        """Expected improvement from the posterior mean ``m`` and standard deviation ``s`` (return units)."""
        m, s = (m - self.mu) / self.sd, s / self.sd
        ei = _gaussian_ei(m - self.best - xi, s)
        if self.upper is not None:  # E[(min(f, upper) - best)^+] = E[(f - best)^+] - E[(f - upper)^+]
            ei = np.maximum(ei - _gaussian_ei(m - self.upper, s), 0.0)
        return ei

    def maximise_ei(self, rng: np.random.Generator, n_random: int = 2000, n_polish: int = 3, xi: float = 0.01,
                    box: tuple[np.ndarray, np.ndarray] | None = None,
                    safe: tuple[float, float] | None = None) -> np.ndarray | None:
        """The theta of largest EI in ``box`` (default: the model's box), shape (n,).

        ``safe`` = (floor, z) restricts the search to the safe set {theta : mean(theta) - z sd(theta) >= floor}
        (SafeOpt's, Sui et al. 2015: the posterior's lower bound above a floor); None when no candidate is safe.
        The polish maximises the unconstrained EI from the best safe candidates, and a polished
        point outside the safe set is refused (then the best safe random candidate is the answer).
        """
        low, high = box if box is not None else (self.low, self.high)
        cands = low + (high - low) * rng.random((n_random, low.size))

        def value(x):
            m, s = self.predict(x)
            ei = self._ei(m, s, xi)
            return ei if safe is None else np.where(m - safe[1] * s >= safe[0], ei, -np.inf)

        ei = value(cands)
        if not np.any(np.isfinite(ei)):
            return None
        best_x, best_v = cands[int(np.argmax(ei))], float(np.max(ei))
        for i in np.argsort(-ei)[:n_polish]:
            if not np.isfinite(ei[i]):  # outside the safe set
                continue
            r = optimize.minimize(lambda x: -float(self.expected_improvement(x[None], xi)[0]), cands[i],
                                  method="L-BFGS-B", bounds=list(zip(low, high)))
            x = np.clip(r.x, low, high)
            v = float(value(x[None])[0])
            if v > best_v:
                best_x, best_v = x, v
        return np.clip(best_x, low, high)
