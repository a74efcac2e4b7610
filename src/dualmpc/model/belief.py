"""Gaussian belief over ``theta = vec([A B])`` and its Bayesian linear regression update.

Conventions (decision D-THETA-VEC): ``theta = vec([A B])`` column-wise, so
``theta[j * n + i] = Theta[i, j]``; the regressor is ``Phi(z) = z' kron I_n`` with
``z = [x; u]``, and ``x_{t+1} = Phi(z_t) theta + w_t`` (eq:regression).

All functions broadcast over leading batch dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import OutOfRangeError, ShapeError

__all__ = [
    "Belief",
    "UpdateForm",
    "blr_update",
    "mahalanobis2",
    "mat",
    "regressor",
    "vec",
]

UpdateForm = Literal["covariance", "joseph", "information"]
_FORMS = ("covariance", "joseph", "information")

F64 = NDArray[np.float64]


def vec(Theta: ArrayLike) -> F64:
    """Column-wise vectorisation ``vec(Theta)``: (..., n, d) -> (..., n d)."""
    T = np.asarray(Theta, dtype=float)
    if T.ndim < 2:
        raise ShapeError(f"Theta: expected shape (..., n, d), found {T.shape}")
    return np.swapaxes(T, -1, -2).reshape(*T.shape[:-2], T.shape[-1] * T.shape[-2])


def mat(theta: ArrayLike, n: int) -> F64:
    """Inverse of :func:`vec`: (..., n d) -> (..., n, d) (the paper's ``mat``)."""
    n = v.integer("n", n, low=1)
    t = np.asarray(theta, dtype=float)
    if t.ndim < 1 or t.shape[-1] % n:
        raise ShapeError(f"theta: expected shape (..., n*d) with n = {n}, found {t.shape}")
    d = t.shape[-1] // n
    return np.swapaxes(t.reshape(*t.shape[:-1], d, n), -1, -2)


def regressor(z: ArrayLike, n: int) -> F64:
    """The regression matrix ``Phi = z' kron I_n``: (..., d) -> (..., n, n d) (eq:regression)."""
    n = v.integer("n", n, low=1)
    za = np.asarray(z, dtype=float)
    eye = np.eye(n)
    return (za[..., None, :, None] * eye[:, None, :]).reshape(*za.shape[:-1], n, za.shape[-1] * n)


def sigma_phi_t(Sigma: F64, z: F64, n: int) -> F64:
    """``Sigma Phi'`` without forming ``Phi``: (..., p, p), (..., d) -> (..., p, n)."""
    p = Sigma.shape[-1]
    d = p // n
    S = Sigma.reshape(*Sigma.shape[:-1], d, n)
    return np.einsum("...ajk,...j->...ak", S, z)


def phi_times(M: F64, z: F64, n: int) -> F64:
    """``Phi M`` for M of shape (..., p, k): returns (..., n, k)."""
    p = M.shape[-2]
    d = p // n
    Mr = M.reshape(*M.shape[:-2], d, n, M.shape[-1])
    return np.einsum("...jak,...j->...ak", Mr, z)


def _sym(M: F64) -> F64:
    return 0.5 * (M + np.swapaxes(M, -1, -2))


def blr_update_unchecked(theta: F64, Sigma: F64, z: F64, x_next: F64, sigma_w2: float, form: str) -> tuple[F64, F64]:
    """Unchecked BLR update (all arrays already validated and broadcastable)."""
    n = x_next.shape[-1]
    if form == "information":
        p = Sigma.shape[-1]
        Lam = np.linalg.inv(Sigma)
        eta = np.einsum("...ij,...j->...i", Lam, theta)
        zz = z[..., :, None] * z[..., None, :]
        Lam_new = Lam + np.kron(zz, np.eye(n)) / sigma_w2
        eta_new = eta + np.einsum("...ij,...j->...i", np.swapaxes(regressor(z, n), -1, -2), x_next) / sigma_w2
        Lam_new = _sym(Lam_new)
        c = np.linalg.cholesky(Lam_new)
        eye = np.broadcast_to(np.eye(p), Lam_new.shape)
        ci = np.linalg.solve(c, eye)
        Sigma_new = np.swapaxes(ci, -1, -2) @ ci
        theta_new = np.einsum("...ij,...j->...i", Sigma_new, eta_new)
        return theta_new, _sym(Sigma_new)
    SPt = sigma_phi_t(Sigma, z, n)  # Sigma Phi', (..., p, n)
    Nmat = sigma_w2 * np.eye(n) + phi_times(SPt, z, n)  # eq:S
    Nmat = _sym(Nmat)
    # K = Sigma Phi' N^{-1}  (eq:K), via a solve with the symmetric N
    K = np.swapaxes(np.linalg.solve(Nmat, np.swapaxes(SPt, -1, -2)), -1, -2)
    pred = phi_times(theta[..., :, None], z, n)[..., 0]
    theta_new = theta + np.einsum("...pk,...k->...p", K, x_next - pred)  # eq:theta_update
    if form == "covariance":
        Sigma_new = Sigma - K @ np.swapaxes(SPt, -1, -2)  # eq:Sigma_update: Sigma - K Phi Sigma
    else:  # joseph: (I - K Phi) Sigma (I - K Phi)' + sigma_w2 K K'
        p = Sigma.shape[-1]
        KPhi = K @ regressor(z, n)
        IKP = np.eye(p) - KPhi
        Sigma_new = IKP @ Sigma @ np.swapaxes(IKP, -1, -2) + sigma_w2 * (K @ np.swapaxes(K, -1, -2))
    return theta_new, _sym(Sigma_new)


def blr_update(
    theta: ArrayLike,
    Sigma: ArrayLike,
    z: ArrayLike,
    x_next: ArrayLike,
    *,
    sigma_w2: float,
    form: UpdateForm = "covariance",
) -> tuple[F64, F64]:
    """One Bayesian linear regression step (eq:S -- eq:Sigma_update).

    Parameters
    ----------
    theta : array_like, shape (..., p)
        Posterior mean ``theta_hat_t``, ``p = n (n + m)``.
    Sigma : array_like, shape (..., p, p)
        Posterior covariance ``Sigma_t`` (symmetric positive definite).
    z : array_like, shape (..., n + m)
        ``z_t = [x_t; u_t]``.
    x_next : array_like, shape (..., n)
        The observed ``x_{t+1}``.
    sigma_w2 : float
        Filter noise variance (> 0).
    form : {"covariance", "joseph", "information"}
        ``"covariance"`` is the paper's recursion (eq:S -- eq:Sigma_update), symmetrised;
        ``"joseph"`` replaces eq:Sigma_update by the Joseph form
        ``(I - K Phi) Sigma (I - K Phi)' + sigma_w2 K K'``, which stays positive
        semidefinite under rounding; ``"information"`` updates the information matrix
        (eq:information_update) and inverts it through its Cholesky factor.

    Returns
    -------
    theta_next : ndarray, shape (..., p)
    Sigma_next : ndarray, shape (..., p, p)
    """
    if form not in _FORMS:
        raise OutOfRangeError(f"form: expected one of {_FORMS}, found {form!r}")
    s2 = v.scalar("sigma_w2", sigma_w2, low=0.0, low_open=True)
    xn = v.array("x_next", x_next, (None,))
    n = xn.shape[-1]
    za = v.array("z", z, (None,))
    d = za.shape[-1]
    if d <= n:
        raise ShapeError(f"z: expected length n + m > n = {n}, found {d}")
    p = n * d
    th = v.array("theta", theta, (p,))
    S = v.positive_definite("Sigma", v.array("Sigma", Sigma, (p, p)))
    v.batch_shape(theta=th.shape[:-1], Sigma=S.shape[:-2], z=za.shape[:-1], x_next=xn.shape[:-1])
    return blr_update_unchecked(th, S, za, xn, s2, form)


def mahalanobis2(theta_true: ArrayLike, theta: ArrayLike, Sigma: ArrayLike) -> F64:
    """``(theta* - theta)' Sigma^{-1} (theta* - theta)``; chi-square with p dof under the posterior."""
    ts = v.array("theta_true", theta_true, (None,))
    p = ts.shape[-1]
    e = ts - v.array("theta", theta, (p,))
    S = v.positive_definite("Sigma", v.array("Sigma", Sigma, (p, p)))
    c = np.linalg.cholesky(S)
    y = np.linalg.solve(c, e[..., None])[..., 0]
    return np.sum(y * y, axis=-1)


@dataclass(frozen=True, eq=False)
class Belief:
    """A Gaussian belief ``theta ~ N(theta_hat, Sigma)`` over ``vec([A B])``, batched.

    Parameters
    ----------
    theta : array_like, shape (..., p)
        Mean ``theta_hat``, ``p = n (n + m)``.
    Sigma : array_like, shape (..., p, p)
        Covariance (symmetric positive definite).
    n : int
        State dimension.
    validate : bool
        Check shapes, finiteness, symmetry and definiteness (default). Internal
        code that has already checked its arrays passes ``False``.
    """

    theta: F64
    Sigma: F64
    n: int
    validate: bool = True

    def __post_init__(self) -> None:
        n = v.integer("n", self.n, low=1)
        if self.validate:
            th = v.array("theta", self.theta, (None,))
            p = th.shape[-1]
            if p % n or p // n <= n:
                raise ShapeError(f"theta: expected length n (n + m) with n = {n}, m >= 1, found {p}")
            S = v.positive_definite("Sigma", v.array("Sigma", self.Sigma, (p, p)))
            v.batch_shape(theta=th.shape[:-1], Sigma=S.shape[:-2])
            object.__setattr__(self, "theta", th)
            object.__setattr__(self, "Sigma", S)

    @property
    def p(self) -> int:
        """Number of parameters."""
        return int(self.theta.shape[-1])

    @property
    def d(self) -> int:
        """``n + m``."""
        return self.p // self.n

    @property
    def m(self) -> int:
        """Input dimension."""
        return self.d - self.n

    @property
    def Theta(self) -> F64:
        """``mat(theta_hat) = [A_hat B_hat]``, shape (..., n, n + m)."""
        return mat(self.theta, self.n)

    @property
    def A(self) -> F64:
        """``A_hat``, shape (..., n, n)."""
        return self.Theta[..., :, : self.n]

    @property
    def B(self) -> F64:
        """``B_hat``, shape (..., n, m)."""
        return self.Theta[..., :, self.n :]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Broadcast batch shape of mean and covariance."""
        return np.broadcast_shapes(self.theta.shape[:-1], self.Sigma.shape[:-2])

    def scaled(self, factor: float) -> Belief:
        """The belief with covariance ``factor * Sigma`` (used for ``G_t``, eq:Gt)."""
        return Belief(self.theta, factor * self.Sigma, self.n, validate=False)

    def update(
        self, x: ArrayLike, u: ArrayLike, x_next: ArrayLike, *, sigma_w2: float, form: UpdateForm = "covariance"
    ) -> Belief:
        """The posterior after observing ``x_next`` from ``(x, u)``; see :func:`blr_update`."""
        xa = v.array("x", x, (self.n,))
        ua = v.array("u", u, (self.m,))
        xn = v.array("x_next", x_next, (self.n,))
        v.batch_shape(x=xa.shape[:-1], u=ua.shape[:-1], x_next=xn.shape[:-1], belief=self.batch_shape)
        xb, ub = _broadcast_leading(xa, ua)
        z = np.concatenate([xb, ub], axis=-1)
        th, S = blr_update(self.theta, self.Sigma, z, xn, sigma_w2=sigma_w2, form=form)
        return Belief(th, S, self.n, validate=False)


def _broadcast_leading(a: F64, b: F64) -> tuple[F64, F64]:
    shape = np.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    return np.broadcast_to(a, (*shape, a.shape[-1])), np.broadcast_to(b, (*shape, b.shape[-1]))
