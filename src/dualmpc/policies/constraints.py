"""State and input-rate constraints of the MPC policies (decision ``D-CONSTRAINTS``), hard or soft.

:class:`MPCConstraints` holds the constraints of the MPC problems of eq. (10) (CE, oracle) and eq. (22)
(dual) beyond the input box of :class:`~dualmpc.policies.base.MPCCost`:

* per-state bounds ``x_min <= x_k <= x_max`` on the predicted states ``k = 1 .. N``;
* stage rows ``C x_k + D u_k <= d`` for ``k = 0 .. N-1`` (``x_0`` is measured: at ``k = 0`` the row
  constrains ``u_0`` only);
* a terminal set ``C_N x_N <= d_N``;
* input-rate limits ``du_min <= u_k - u_{k-1} <= du_max`` for ``k = 0 .. N-1``, ``u_{-1}`` the input
  applied at the previous step (always hard).

With the predicted states ``X = Omega x_0 + Gamma U`` of
:func:`~dualmpc.qp.condense.prediction_matrices`, every constraint is a row ``g' U <= h`` over the
stacked inputs (:func:`constraint_rows`). A soft row gets its own slack ``s >= 0`` (``g' U - s <= h``),
priced by ``slack_l1 s + slack_l2 s^2 / 2`` (:func:`augmented_qp`). :func:`solve_constrained` solves the
condensed QP with its rows by :func:`~dualmpc.qp.dense.solve_qp`, falls back to the all-soft problem
where the hard one is infeasible, and backs the state rows off by the predicted state's standard
deviation under the belief's covariance (:func:`state_sensitivity`) when asked.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc._codes import BNB_NODE_LIMIT, STATUS_FAILED, STATUS_INFEASIBLE
from dualmpc.exceptions import InfeasibleError, InvalidTypeError, NonFiniteError, OutOfRangeError, ShapeError
from dualmpc.policies.base import MPCCost, checked_keywords
from dualmpc.qp.condense import CondensedQP, predict_states, prediction_matrices
from dualmpc.qp.dense import QPSolution, solve_qp

__all__ = [
    "SOFT_GROUPS",
    "ConstrainedSolution",
    "ConstraintRows",
    "MPCConstraints",
    "augmented_qp",
    "check_constraints",
    "constraint_rows",
    "row_backoff",
    "solve_constrained",
    "state_sensitivity",
]

F64 = NDArray[np.float64]

SOFT_GROUPS = ("x", "stage", "terminal")
"""The state-constraint groups that may be soft: state bounds, stage rows, terminal set."""

_FIELDS = (
    "x_min",
    "x_max",
    "C",
    "D",
    "d",
    "C_N",
    "d_N",
    "du_min",
    "du_max",
    "soft",
    "slack_l1",
    "slack_l2",
    "fallback",
    "tighten",
    "kappa",
)

_BOX_TOL = 1e-9
"""``u_prev`` counts as inside the input box when it is within ``_BOX_TOL * max(1, |u_prev|)`` of it."""


def _optional(name: str, value: Any, ndim: int, *, finite: bool) -> F64 | None:
    """``value`` as a read-only float array of ``ndim`` dimensions (or a scalar for ``ndim = 1``), or None."""
    if value is None:
        return None
    if isinstance(value, (str, bytes)):
        raise InvalidTypeError(f"{name}: expected a real number or array, found {type(value).__name__}")
    arr = v.as_float_array(name, value)
    if arr.ndim != ndim and not (ndim == 1 and arr.ndim == 0):
        want = "a scalar or shape (k,)" if ndim == 1 else "shape (p, k)"
        raise ShapeError(f"{name}: expected {want}, found shape {arr.shape}")
    if np.any(np.isnan(arr)):
        i = tuple(int(j) for j in np.argwhere(np.isnan(arr))[0]) if arr.ndim else ()
        raise NonFiniteError(f"{name}: expected numbers{'' if finite else ' or +-inf'}, found NaN at index {i}")
    if finite:
        v.check_finite(name, arr)
    arr = np.array(arr)
    arr.setflags(write=False)
    return arr


def _length(arr: F64 | None, axis: int) -> int | None:
    """The length ``arr`` fixes (None for a scalar or an absent field)."""
    if arr is None or arr.ndim == 0:
        return None
    return int(arr.shape[axis])


@dataclass(frozen=True, eq=False)
class MPCConstraints:
    """State and input-rate constraints of the MPC problems (eq. (10), eq. (22)), hard or soft (``D-CONSTRAINTS``).

    Every field is optional; a field left out constrains nothing. The sizes ``n`` and ``m`` are checked
    against an :class:`~dualmpc.policies.base.MPCCost` by :func:`check_constraints` (which every policy
    calls when it is built).

    Parameters
    ----------
    x_min, x_max : array_like, shape (n,), optional
        Bounds on the predicted states ``x_1 .. x_N``; ``-inf`` / ``+inf`` entries bound nothing, a
        scalar stands for every state. ``x_min <= x_max``; NaN, ``x_min = +inf`` and ``x_max = -inf`` are
        refused.
    C : array_like, shape (p, n), optional
    D : array_like, shape (p, m), optional
    d : array_like, shape (p,), optional
        Stage rows ``C x_k + D u_k <= d`` for ``k = 0 .. N-1`` (finite). ``d`` is needed with ``C`` or
        ``D``; a missing ``C`` or ``D`` is zero. At ``k = 0`` the measured ``x_0`` enters as a constant.
    C_N : array_like, shape (pN, n), optional
    d_N : array_like, shape (pN,), optional
        Terminal set ``C_N x_N <= d_N`` (finite; both or neither).
    du_min, du_max : array_like, shape (m,), optional
        Input-rate limits ``du_min <= u_k - u_{k-1} <= du_max``, ``k = 0 .. N-1``, with ``u_{-1}`` the
        previous input (the policies' ``u_prev``); ``+-inf`` entries limit nothing, a scalar stands for
        every input. ``du_min <= 0 <= du_max``: together with the input box and ``u_prev`` inside it,
        holding the input (``u_k = u_{k-1}``) is always feasible, which is why rate limits are always
        hard.
    soft : iterable of {"x", "stage", "terminal"}
        The state-constraint groups that are soft (default none: all hard). A single name may be given
        as a string.
    slack_l1 : float
        Weight ``rho > 0`` of the exact L1 penalty of the slacks (default ``1e4``): a soft problem's
        solution equals the hard one's whenever the hard one is feasible and ``rho`` exceeds the largest
        multiplier of its state rows.
    slack_l2 : float
        Weight ``> 0`` of the quadratic term ``slack_l2 s^2 / 2`` (default ``1e-2``), which keeps the
        augmented Hessian positive definite in the slacks; it does not change where the penalty is exact.
    fallback : {"soft", "raise"}
        A hard-constrained QP without a feasible point: re-solve that batch item with every
        state-constraint group soft and flag it (``info["fallback"]``, default), or raise
        :class:`~dualmpc.exceptions.InfeasibleError` naming ``constraints.fallback``.
    tighten : {"none", "sigma"}
        ``"sigma"``: back every state row off by ``kappa`` times the standard deviation of its left-hand
        side under the belief's covariance, propagated to first order along the plan of a first solve
        without back-off (:func:`state_sensitivity`, :func:`row_backoff`); the QP is then solved again.
        Only the policies with a belief (CE, dual) tighten; the oracle knows the model and does not.
    kappa : float
        Back-off in standard deviations, ``>= 0`` (finite).

    Raises
    ------
    ShapeError, NonFiniteError, OutOfRangeError, InvalidTypeError
        A field of the wrong shape or sizes that disagree (``C`` and ``d`` of different ``p``), NaN or an
        infinity where finite numbers are needed, ``x_min > x_max``, ``du_min > 0``, ``du_max < 0``, an
        unknown soft group, fallback or tightening, a weight ``<= 0``, ``kappa < 0``, a string where a
        number is expected. Each message names the field.
    """

    x_min: F64 | None = None
    x_max: F64 | None = None
    C: F64 | None = None
    D: F64 | None = None
    d: F64 | None = None
    C_N: F64 | None = None
    d_N: F64 | None = None
    du_min: F64 | None = None
    du_max: F64 | None = None
    soft: frozenset[str] = frozenset()
    slack_l1: float = 1e4
    slack_l2: float = 1e-2
    fallback: Literal["soft", "raise"] = "soft"
    tighten: Literal["none", "sigma"] = "none"
    kappa: float = 0.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("x_min", "x_max", "du_min", "du_max"):
            set_(self, name, _optional(name, getattr(self, name), 1, finite=False))
        for name in ("C", "D", "C_N"):
            set_(self, name, _optional(name, getattr(self, name), 2, finite=True))
        for name in ("d", "d_N"):
            arr = _optional(name, getattr(self, name), 1, finite=True)
            if arr is not None and arr.ndim == 0:
                raise ShapeError(f"{name}: expected shape (p,), found a scalar")
            set_(self, name, arr)
        self._check_bounds("x_min", "x_max", self.x_min, self.x_max)
        self._check_bounds("du_min", "du_max", self.du_min, self.du_max)
        for name, arr, bad, want in (("du_min", self.du_min, 0.0, "<= 0"), ("du_max", self.du_max, 0.0, ">= 0")):
            if arr is None:
                continue
            wrong = arr > bad if name == "du_min" else arr < bad
            if np.any(wrong):
                i = int(np.flatnonzero(np.atleast_1d(wrong))[0])
                raise OutOfRangeError(
                    f"{name}: expected {name} {want} (holding the input must stay feasible), "
                    f"found {name}[{i}] = {np.atleast_1d(arr)[i]:g}"
                )
        self._check_stage()
        if (self.C_N is None) != (self.d_N is None):
            missing = "d_N" if self.d_N is None else "C_N"
            raise ShapeError(f"{missing}: expected an array with {'C_N' if missing == 'd_N' else 'd_N'}, found None")
        if self.C_N is not None and self.d_N is not None and self.C_N.shape[0] != self.d_N.shape[0]:
            raise ShapeError(
                f"C_N, d_N: expected the same number of rows, found C_N {self.C_N.shape} and d_N {self.d_N.shape}"
            )
        set_(self, "soft", self._soft_groups(self.soft))
        set_(self, "slack_l1", v.scalar("slack_l1", self.slack_l1, low=0.0, low_open=True))
        set_(self, "slack_l2", v.scalar("slack_l2", self.slack_l2, low=0.0, low_open=True))
        if self.fallback not in ("soft", "raise"):
            raise OutOfRangeError(f"fallback: expected 'soft' or 'raise', found {self.fallback!r}")
        if self.tighten not in ("none", "sigma"):
            raise OutOfRangeError(f"tighten: expected 'none' or 'sigma', found {self.tighten!r}")
        set_(self, "kappa", v.scalar("kappa", self.kappa, low=0.0))

    @staticmethod
    def _check_bounds(lo_name: str, hi_name: str, lo: F64 | None, hi: F64 | None) -> None:
        if lo is not None and np.any(lo == np.inf):
            raise OutOfRangeError(f"{lo_name}: expected {lo_name} < +inf (an empty set otherwise), found +inf")
        if hi is not None and np.any(hi == -np.inf):
            raise OutOfRangeError(f"{hi_name}: expected {hi_name} > -inf (an empty set otherwise), found -inf")
        if lo is None or hi is None:
            return
        try:
            lob, hib = np.broadcast_arrays(np.atleast_1d(lo), np.atleast_1d(hi))
        except ValueError:
            raise ShapeError(
                f"{lo_name}, {hi_name}: expected the same length, found shapes {lo.shape} and {hi.shape}"
            ) from None
        if np.any(lob > hib):
            i = int(np.flatnonzero(lob > hib)[0])
            raise OutOfRangeError(
                f"{lo_name}, {hi_name}: expected {lo_name} <= {hi_name}, found {lo_name}[{i}] = {lob[i]:g} > "
                f"{hi_name}[{i}] = {hib[i]:g}"
            )

    def _check_stage(self) -> None:
        C, D, d = self.C, self.D, self.d
        if C is None and D is None:
            if d is not None:
                raise ShapeError("C, D: expected C or D with d (the stage rows C x_k + D u_k <= d), found neither")
            return
        if d is None:
            raise ShapeError(f"d: expected shape (p,) with {'C' if C is not None else 'D'} given, found None")
        for name, arr in (("C", C), ("D", D)):
            if arr is not None and arr.shape[0] != d.shape[0]:
                raise ShapeError(f"{name}, d: expected the same number of rows, found {name} {arr.shape}, d {d.shape}")

    @staticmethod
    def _soft_groups(soft: object) -> frozenset[str]:
        if isinstance(soft, str):
            soft = (soft,)
        if not isinstance(soft, Iterable):
            raise InvalidTypeError(f"soft: expected a collection of {list(SOFT_GROUPS)}, found {type(soft).__name__}")
        groups = list(soft)
        for g in groups:
            if g not in SOFT_GROUPS:
                raise OutOfRangeError(f"soft: expected groups among {list(SOFT_GROUPS)}, found {g!r}")
        return frozenset(groups)

    @property
    def n(self) -> int | None:
        """The state dimension the fields fix (None when none does: scalar or absent state bounds and rows)."""
        for arr, axis in ((self.x_min, 0), (self.x_max, 0), (self.C, 1), (self.C_N, 1)):
            size = _length(arr, axis)
            if size is not None:
                return size
        return None

    @property
    def m(self) -> int | None:
        """The input dimension the fields fix (None when none does)."""
        for arr, axis in ((self.D, 1), (self.du_min, 0), (self.du_max, 0)):
            size = _length(arr, axis)
            if size is not None:
                return size
        return None

    @property
    def rate_limited(self) -> bool:
        """Whether any finite input-rate limit is set (the policies then need ``u_prev``)."""
        return any(a is not None and bool(np.any(np.isfinite(a))) for a in (self.du_min, self.du_max))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MPCConstraints:
        """Build from a mapping with the field names as keys.

        Raises
        ------
        UnknownKeywordError
            A key that is not a field.
        """
        return cls(**checked_keywords("MPCConstraints", data, _FIELDS))


def check_constraints(constraints: object, cost: MPCCost) -> MPCConstraints:
    """``constraints`` if it is an :class:`MPCConstraints` whose sizes match ``cost``'s ``n`` and ``m``.

    Raises
    ------
    InvalidTypeError
        Not an :class:`MPCConstraints`.
    ShapeError
        A field of another ``n`` or ``m`` than the cost's, naming the field.
    """
    if not isinstance(constraints, MPCConstraints):
        raise InvalidTypeError(f"constraints: expected an MPCConstraints, found {type(constraints).__name__}")
    n, m = cost.n, cost.m
    checks = (("x_min", 0, n), ("x_max", 0, n), ("C", 1, n), ("C_N", 1, n), ("D", 1, m), ("du_min", 0, m),
              ("du_max", 0, m))  # fmt: skip
    for name, axis, want in checks:
        arr = getattr(constraints, name)
        size = _length(arr, axis)
        if size is not None and size != want:
            what = "states" if want == n and name not in ("D", "du_min", "du_max") else "inputs"
            raise ShapeError(
                f"constraints.{name}: expected {want} {what} (from the cost) along axis {axis}, found shape {arr.shape}"
            )
    return constraints


# ----------------------------------------------------------------------------------------------------------------------
# the rows over the stacked inputs


@dataclass(frozen=True, eq=False)
class ConstraintRows:
    """The constraints as rows ``G U <= h`` over the stacked inputs ``U = [u_0; ...; u_{N-1}]``.

    The state rows come first (groups ``"x"``, ``"stage"``, ``"terminal"``, in that order), then the rate
    rows (``"rate"``). Rows whose bound is infinite are left out. A state row ``r`` reads
    ``c_r' x_k + e_r' u_k <= b_r`` at step ``k = step[r]`` (``e_r = 0`` except for stage rows), so that
    ``h - G U = b_r - c_r' x_k - e_r' u_k``, its distance to the bound along the prediction.

    Attributes
    ----------
    G : ndarray, shape (..., r, N m)
    h : ndarray, shape (..., r)
        With a back-off, ``h`` of the state rows is lowered by it.
    group : ndarray of str, shape (r,)
        ``"x"``, ``"stage"``, ``"terminal"`` or ``"rate"``.
    step : ndarray of int, shape (r,)
        ``k``: the predicted state ``x_k`` (``1 .. N`` for ``"x"``, ``N`` for ``"terminal"``) or the input
        ``u_k`` (``0 .. N-1`` for ``"stage"`` and ``"rate"``).
    index : ndarray of int, shape (r,)
        The state (``"x"``), the row of ``C``/``D`` or ``C_N``, or the input (``"rate"``).
    side : ndarray of int, shape (r,)
        ``+1`` for an upper bound (``x_max``, ``du_max``, every stage and terminal row), ``-1`` for a lower one.
    soft : ndarray of bool, shape (r,)
        Whether the row is in a soft group (rate rows never are).
    state_coef : ndarray, shape (r_state, n)
        ``c_r`` of the state rows, the direction the back-off is taken along.
    """

    G: F64
    h: F64
    group: NDArray[np.str_]
    step: NDArray[np.int64]
    index: NDArray[np.int64]
    side: NDArray[np.int64]
    soft: NDArray[np.bool_]
    state_coef: F64

    @property
    def n_state(self) -> int:
        """Number of state rows (groups ``"x"``, ``"stage"``, ``"terminal"``), the first rows."""
        return int(self.state_coef.shape[0])


def _state_rows(cons: MPCConstraints, n: int, m: int, N: int) -> tuple[list[tuple[str, int, int, int]], F64, F64, F64]:
    """Labels ``(group, step, index, side)``, ``c`` (r, n), ``e`` (r, m) and ``b`` (r,) of the finite state rows."""
    labels: list[tuple[str, int, int, int]] = []
    cs: list[F64] = []
    es: list[F64] = []
    bs: list[float] = []
    eye = np.eye(n)
    xmin = None if cons.x_min is None else np.broadcast_to(cons.x_min, (n,))
    xmax = None if cons.x_max is None else np.broadcast_to(cons.x_max, (n,))
    for k in range(1, N + 1):
        for i in range(n):
            if xmax is not None and np.isfinite(xmax[i]):
                labels.append(("x", k, i, 1))
                cs.append(eye[i])
                es.append(np.zeros(m))
                bs.append(float(xmax[i]))
            if xmin is not None and np.isfinite(xmin[i]):
                labels.append(("x", k, i, -1))
                cs.append(-eye[i])
                es.append(np.zeros(m))
                bs.append(-float(xmin[i]))
    if cons.d is not None:
        p = cons.d.shape[0]
        C = np.zeros((p, n)) if cons.C is None else cons.C
        D = np.zeros((p, m)) if cons.D is None else cons.D
        for k in range(N):
            for j in range(p):
                labels.append(("stage", k, j, 1))
                cs.append(C[j])
                es.append(D[j])
                bs.append(float(cons.d[j]))
    if cons.C_N is not None and cons.d_N is not None:
        for j in range(cons.d_N.shape[0]):
            labels.append(("terminal", N, j, 1))
            cs.append(cons.C_N[j])
            es.append(np.zeros(m))
            bs.append(float(cons.d_N[j]))
    r = len(labels)
    return labels, np.array(cs).reshape(r, n), np.array(es).reshape(r, m), np.array(bs).reshape(r)


def _rate_rows(cons: MPCConstraints, m: int, N: int) -> tuple[list[tuple[str, int, int, int]], F64, F64, F64]:
    """Labels, ``G`` (r, N m), ``b`` (r,) and the weight (r, m) of ``u_prev`` in ``h`` of the finite rate rows."""
    labels: list[tuple[str, int, int, int]] = []
    rows: list[F64] = []
    bs: list[float] = []
    prev: list[F64] = []
    dmin = None if cons.du_min is None else np.broadcast_to(cons.du_min, (m,))
    dmax = None if cons.du_max is None else np.broadcast_to(cons.du_max, (m,))
    for k in range(N):
        for i in range(m):
            for side, bound in ((1, dmax), (-1, dmin)):
                if bound is None or not np.isfinite(bound[i]):
                    continue
                g = np.zeros(N * m)
                g[k * m + i] = side  # side (u_k - u_{k-1}) <= side bound
                if k > 0:
                    g[(k - 1) * m + i] = -side
                w = np.zeros(m)
                if k == 0:
                    w[i] = side  # u_{-1} = u_prev moves to the right-hand side
                labels.append(("rate", k, i, side))
                rows.append(g)
                bs.append(side * float(bound[i]))
                prev.append(w)
    r = len(labels)
    return labels, np.array(rows).reshape(r, N * m), np.array(bs).reshape(r), np.array(prev).reshape(r, m)


def constraint_rows(
    constraints: MPCConstraints,
    A: F64,
    B: F64,
    x0: F64,
    N: int,
    *,
    u_prev: F64 | None = None,
    backoff: F64 | None = None,
) -> ConstraintRows:
    """The constraints as rows ``G U <= h`` over the stacked inputs, for the model ``x_{k+1} = A x_k + B u_k``.

    With ``X = Omega x_0 + Gamma U`` (:func:`~dualmpc.qp.condense.prediction_matrices`), a state row
    ``c' x_k + e' u_k <= b`` becomes ``(c' Gamma_k + e' E_k) U <= b - c' Omega_k x_0`` (``E_k`` selects
    ``u_k``); a rate row ``side (u_k - u_{k-1}) <= side bound`` has ``u_{-1} = u_prev`` on the right.
    Broadcasts over the leading dimensions of ``A``, ``B``, ``x0``, ``u_prev`` and ``backoff`` like
    :func:`~dualmpc.qp.condense.condense`.

    Parameters
    ----------
    constraints : MPCConstraints
        Checked against the sizes of ``B`` beforehand (:func:`check_constraints`).
    A : ndarray, shape (..., n, n)
    B : ndarray, shape (..., n, m)
    x0 : ndarray, shape (..., n)
        The measured state.
    N : int
        Horizon.
    u_prev : ndarray, shape (..., m), optional
        The previous input ``u_{-1}``; needed when finite rate limits are set.
    backoff : ndarray, shape (..., r_state), optional
        Subtracted from ``h`` of the state rows (:func:`row_backoff`).

    Returns
    -------
    ConstraintRows
    """
    n, m = B.shape[-2], B.shape[-1]
    slabels, cs, es, bs = _state_rows(constraints, n, m, N)
    rlabels, Gr, br, wr = _rate_rows(constraints, m, N)
    Omega, Gamma = prediction_matrices(A, B, N)
    batch = Gamma.shape[:-2]
    Gk = Gamma.reshape(*batch, N + 1, n, N * m)
    steps = np.array([lab[1] for lab in slabels], dtype=np.int64)
    rs = steps.size
    esel = np.zeros((rs, N * m))
    for r, (group, k, _, _) in enumerate(slabels):
        if group == "stage":
            esel[r, k * m : (k + 1) * m] = es[r]
    Gs = np.einsum("rn,...rnj->...rj", cs, Gk[..., steps, :, :]) + esel
    Xfree = np.einsum("...kij,...j->...ki", Omega.reshape(*Omega.shape[:-2], N + 1, n, n), x0)  # (..., N+1, n)
    hs = bs - np.einsum("rn,...rn->...r", cs, Xfree[..., steps, :])
    if backoff is not None:
        hs = hs - backoff
    if rlabels:
        if u_prev is None:
            raise ShapeError(f"u_prev: expected the previous input, shape (..., {m}), with rate limits, found None")
        hr = br + np.einsum("rm,...m->...r", wr, u_prev)
    else:
        hr = np.broadcast_to(br, (*hs.shape[:-1], 0))
    full = np.broadcast_shapes(Gs.shape[:-2], hs.shape[:-1], hr.shape[:-1])
    G = np.concatenate([np.broadcast_to(Gs, (*full, rs, N * m)), np.broadcast_to(Gr, (*full, *Gr.shape))], axis=-2)
    h = np.concatenate([np.broadcast_to(hs, (*full, rs)), np.broadcast_to(hr, (*full, hr.shape[-1]))], axis=-1)
    labels = slabels + rlabels
    return ConstraintRows(
        G=G,
        h=h,
        group=np.array([lab[0] for lab in labels], dtype=str),
        step=np.array([lab[1] for lab in labels], dtype=np.int64),
        index=np.array([lab[2] for lab in labels], dtype=np.int64),
        side=np.array([lab[3] for lab in labels], dtype=np.int64),
        soft=np.array([lab[0] in constraints.soft for lab in labels], dtype=bool),
        state_coef=cs,
    )


def augmented_qp(
    qp: CondensedQP, lb: F64, ub: F64, rows: ConstraintRows, soft: NDArray[np.bool_], slack_l1: float, slack_l2: float
) -> tuple[F64, F64, F64, F64, F64, F64]:
    """The QP over ``[U; s]`` with one slack per soft row: ``(H, f, lb, ub, G, h)`` for :func:`~dualmpc.qp.dense.solve_qp`.

    ``H_aug = blkdiag(H, slack_l2 I)``, ``f_aug = [f; slack_l1 1]``, rows ``g' U - s <= h`` for the soft
    rows and ``g' U <= h`` for the others, ``0 <= s <= s_max``. ``s_max = 1 + 2 max(0, max_box g'U - h)``
    (``+inf`` with an infinite input bound) exceeds every violation the input box allows, so it never
    binds; it keeps the box finite for the branch and bound of a non-convex dual QP. With
    ``slack_l1 > 0`` the optimal slack is the violation ``max(0, g'U - h)`` of its row.
    """
    H, f = qp.H, qp.f
    k = f.shape[-1]
    idx = np.flatnonzero(soft)
    ns = idx.size
    Hb = H.shape[:-2]
    H_aug = np.zeros((*Hb, k + ns, k + ns))
    H_aug[..., :k, :k] = H
    H_aug[..., k:, k:] = slack_l2 * np.eye(ns)
    f_aug = np.concatenate([f, np.broadcast_to(slack_l1, (*f.shape[:-1], ns))], axis=-1)
    S = np.zeros((rows.G.shape[-2], ns))
    S[idx, np.arange(ns)] = -1.0
    G_aug = np.concatenate([rows.G, np.broadcast_to(S, (*rows.G.shape[:-2], *S.shape))], axis=-1)
    Gs = rows.G[..., idx, :]
    with np.errstate(invalid="ignore"):
        top = np.sum(np.where(Gs > 0, Gs * ub, 0.0) + np.where(Gs < 0, Gs * lb, 0.0), axis=-1)
    smax = 1.0 + 2.0 * np.maximum(0.0, top - rows.h[..., idx])
    lb_aug = np.concatenate([lb, np.zeros(ns)])
    ub_aug = np.concatenate([np.broadcast_to(ub, (*smax.shape[:-1], k)), smax], axis=-1)
    return H_aug, f_aug, lb_aug, ub_aug, G_aug, rows.h


# ----------------------------------------------------------------------------------------------------------------------
# cautious tightening


def state_sensitivity(A: F64, B: F64, x0: F64, U: F64) -> F64:
    """First-order sensitivity ``J_k = d x_k / d theta`` of the predicted states along a plan.

    ``theta = vec([A B])`` column-wise (``D-THETA-VEC``); along ``x_{k+1} = A x_k + B u_k`` with the plan
    ``U`` held fixed, ``J_{k+1} = A J_k + (z_k' kron I_n)`` with ``z_k = [x_k; u_k]`` and ``J_0 = 0``. The
    first-order covariance of ``x_k`` under ``theta ~ N(theta_hat, Sigma)`` is ``J_k Sigma J_k'``.

    Parameters
    ----------
    A : ndarray, shape (..., n, n)
    B : ndarray, shape (..., n, m)
    x0 : ndarray, shape (..., n)
    U : ndarray, shape (..., N, m)

    Returns
    -------
    ndarray, shape (..., N + 1, n, n (n + m))
    """
    n = A.shape[-1]
    N = U.shape[-2]
    X = predict_states(A, B, x0, U)
    batch = X.shape[:-2]
    d = n + B.shape[-1]
    J = np.zeros((*batch, N + 1, n, n * d))
    eye = np.eye(n)
    Ab = np.broadcast_to(A, (*batch, n, n))
    for k in range(N):
        z = np.concatenate([X[..., k, :], np.broadcast_to(U[..., k, :], (*batch, U.shape[-1]))], axis=-1)
        kron = (z[..., None, :, None] * eye[:, None, :]).reshape(*batch, n, d * n)  # [i, j n + l] = z_j delta_il
        J[..., k + 1, :, :] = Ab @ J[..., k, :, :] + kron
    return J


def row_backoff(rows: ConstraintRows, J: F64, Sigma: F64, kappa: float) -> F64:
    """``kappa`` times the standard deviation of each state row's ``c_r' x_k`` under ``Sigma``, shape (..., r_state).

    ``sqrt(c_r' J_k Sigma J_k' c_r)`` with ``J`` of :func:`state_sensitivity` (first order along the plan);
    a stage row at ``k = 0`` has ``J_0 = 0`` (``x_0`` is measured) and no back-off.
    """
    steps = rows.step[: rows.n_state]
    v_ = np.einsum("rn,...rnp->...rp", rows.state_coef, J[..., steps, :, :])
    var = np.einsum("...rp,...pq,...rq->...r", v_, Sigma, v_)
    return np.asarray(kappa * np.sqrt(np.maximum(var, 0.0)))


# ----------------------------------------------------------------------------------------------------------------------
# the solve


@dataclass(frozen=True, eq=False)
class ConstrainedSolution:
    """What :func:`solve_constrained` returns: the plan, the QP solution and the diagnostics of ``D-CONSTRAINTS``.

    Attributes
    ----------
    U : ndarray, shape (..., N, m)
    qp : QPSolution
        The solve of the problem as stated (hard groups hard; over ``[U; s]`` when a group is soft); a
        batch item it found infeasible has NaN there and its answer in ``info["fallback_qp"]``.
    info : dict
        ``slack`` (..., r_state): the slack of each state row (0 for a row that was hard in that item's
        solve); ``fallback`` (...) bool; ``status`` (...) int8, the final QP status of each item;
        ``rows``: the :class:`ConstraintRows` solved; ``backoff`` (..., r_state) with ``tighten="sigma"``;
        ``fallback_qp``: the all-soft re-solve of the fallback items (flat, in C order), when any.
    """

    U: F64
    qp: QPSolution
    info: dict[str, Any]


def _flat_items(a: F64, batch: tuple[int, ...], ntail: int, idx: NDArray[np.intp]) -> F64:
    full = np.broadcast_to(a, (*batch, *a.shape[a.ndim - ntail :]))
    return np.asarray(full.reshape(-1, *a.shape[a.ndim - ntail :])[idx])


QP_TOL = 1e-10
"""The relative KKT tolerance the constrained QPs are certified to (``solve_qp``'s default)."""
QP_RETRY_TOL = 1e-8
"""The tolerance of the second solve of a batch in which some QP missed :data:`QP_TOL` (:func:`_certified_qp`)."""


def _certified_qp(*arrays: Any, **options: Any) -> QPSolution:
    """:func:`~dualmpc.qp.dense.solve_qp` certified to :data:`QP_TOL`, else the batch again to :data:`QP_RETRY_TOL`.

    The non-convex QPs of the dual with tightened or hard state rows (Hessian entries of order ``alpha W``,
    ``1e3 .. 1e4`` at the paper's prior) can end at a vertex whose relative KKT residual is a few ``1e-9``;
    such a batch is solved once more with the looser tolerance (its residual stays visible in ``kkt``), and
    a QP that misses that one too raises :class:`~dualmpc.exceptions.UncertifiedSolutionError`.
    """
    sol = solve_qp(*arrays, tol=QP_TOL, on_failure="flag", **options)
    if np.any(sol.status == STATUS_FAILED):
        sol = solve_qp(*arrays, tol=QP_RETRY_TOL, on_failure="raise", **options)
    return sol


def _solve_rows(
    qp: CondensedQP,
    cost: MPCCost,
    cons: MPCConstraints,
    rows: ConstraintRows,
    *,
    nonconvex: Literal["global", "raise"],
    node_limit: int,
    warm_start: ArrayLike | None,
) -> ConstrainedSolution:
    k = cost.N * cost.m
    ns_state = rows.n_state
    arrays = augmented_qp(qp, cost.lb, cost.ub, rows, rows.soft, cons.slack_l1, cons.slack_l2)
    sol = _certified_qp(*arrays, nonconvex=nonconvex, node_limit=node_limit, warm_start=warm_start, validate=False)
    batch = sol.status.shape
    U = np.array(sol.u[..., :k])
    slack = np.zeros((*batch, ns_state))
    slack[..., rows.soft[:ns_state]] = sol.u[..., k:]
    status = np.array(sol.status)
    infeasible = sol.status == STATUS_INFEASIBLE
    info: dict[str, Any] = {"fallback": np.array(infeasible), "rows": rows}
    if infeasible.any():
        items = np.flatnonzero(infeasible.reshape(-1))
        if cons.fallback == "raise":
            where = [tuple(int(j) for j in np.unravel_index(i, batch)) for i in items[:5]]
            raise InfeasibleError(
                "constraints.fallback: expected a feasible hard-constrained QP (fallback='raise'), found no "
                f"feasible input sequence for batch item(s) {where}{' ...' if items.size > 5 else ''} "
                f"({items.size} in all); make the state constraints soft or use fallback='soft'"
            )
        all_soft = np.concatenate([np.ones(ns_state, dtype=bool), np.zeros(rows.soft.size - ns_state, dtype=bool)])
        sub_qp = CondensedQP(
            H=_flat_items(qp.H, batch, 2, items), f=_flat_items(qp.f, batch, 1, items), c=np.zeros(items.size)
        )
        sub_rows = ConstraintRows(
            G=_flat_items(rows.G, batch, 2, items),
            h=_flat_items(rows.h, batch, 1, items),
            group=rows.group,
            step=rows.step,
            index=rows.index,
            side=rows.side,
            soft=all_soft,
            state_coef=rows.state_coef,
        )
        sub = _certified_qp(
            *augmented_qp(sub_qp, cost.lb, cost.ub, sub_rows, all_soft, cons.slack_l1, cons.slack_l2),
            nonconvex=nonconvex,
            node_limit=node_limit,
            validate=False,
        )
        U.reshape(-1, k)[items] = sub.u[:, :k]
        slack.reshape(-1, ns_state)[items] = sub.u[:, k:]
        status.reshape(-1)[items] = sub.status
        info["fallback_qp"] = sub
    info["slack"] = slack
    info["status"] = status
    return ConstrainedSolution(U=U.reshape(*batch, cost.N, cost.m), qp=sol, info=info)


def solve_constrained(
    qp: CondensedQP,
    cost: MPCCost,
    constraints: MPCConstraints,
    A: F64,
    B: F64,
    x0: F64,
    *,
    u_prev: F64 | None = None,
    Sigma: F64 | None = None,
    nonconvex: Literal["global", "raise"] = "global",
    node_limit: int = BNB_NODE_LIMIT,
    warm_start: ArrayLike | None = None,
) -> ConstrainedSolution:
    """The condensed MPC QP (eq. (10) or eq. (22)) with the rows of ``constraints``, solved by :func:`~dualmpc.qp.dense.solve_qp`.

    The rows come from :func:`constraint_rows` with the model ``A``, ``B`` the QP was condensed with;
    soft groups get their slacks (:func:`augmented_qp`). A batch item whose hard problem is infeasible is
    re-solved with every state-constraint group soft (``fallback="soft"``, flagged in
    ``info["fallback"]``) or raises (``fallback="raise"``). With ``tighten="sigma"`` and a covariance
    ``Sigma``, the plan of this first solve gives the back-off (:func:`state_sensitivity`,
    :func:`row_backoff`) and the problem is solved again with the state rows backed off; ``kappa = 0``
    skips the second solve (the back-off is 0).

    Parameters
    ----------
    qp : CondensedQP
        The condensed cost (its ``H`` need not be positive definite with ``nonconvex="global"``).
    cost : MPCCost
    constraints : MPCConstraints
    A : ndarray, shape (..., n, n)
    B : ndarray, shape (..., n, m)
    x0 : ndarray, shape (..., n)
    u_prev : ndarray, shape (..., m), optional
        The previous input, needed with rate limits.
    Sigma : ndarray, shape (..., p, p), optional
        The parameter covariance, for ``tighten="sigma"`` (ignored without it).
    nonconvex : {"global", "raise"}
        Passed to :func:`~dualmpc.qp.dense.solve_qp`.
    node_limit : int
        Branch-and-bound nodes per QP.
    warm_start : array_like of int, optional
        Working set of the first solve (``qp.active`` of a previous one of the same size).

    Returns
    -------
    ConstrainedSolution

    Raises
    ------
    InfeasibleError
        A hard problem without a feasible point and ``fallback="raise"`` (naming ``constraints.fallback``).
    """
    rows = constraint_rows(constraints, A, B, x0, cost.N, u_prev=u_prev)
    out = _solve_rows(qp, cost, constraints, rows, nonconvex=nonconvex, node_limit=node_limit, warm_start=warm_start)
    if constraints.tighten != "sigma" or Sigma is None:
        return out
    J = state_sensitivity(A, B, x0, out.U)
    backoff = row_backoff(rows, J, Sigma, constraints.kappa)
    if constraints.kappa > 0.0:
        tight = constraint_rows(constraints, A, B, x0, cost.N, u_prev=u_prev, backoff=backoff)
        out = _solve_rows(qp, cost, constraints, tight, nonconvex=nonconvex, node_limit=node_limit, warm_start=None)
    out.info["backoff"] = backoff
    return out


def check_u_prev(u_prev: ArrayLike | None, constraints: MPCConstraints, cost: MPCCost) -> F64 | None:
    """The policies' ``u_prev``: shape (..., m), finite, inside the input box; required with rate limits.

    Raises
    ------
    ShapeError
        ``u_prev`` missing with rate limits set, or of the wrong shape.
    NonFiniteError, InvalidTypeError
        NaN or infinite entries, a string.
    OutOfRangeError
        Outside the input box (the rate limits might then have no feasible input).
    """
    if u_prev is None:
        if constraints.rate_limited:
            raise ShapeError(
                f"u_prev: expected the previous input, shape (..., {cost.m}), with input-rate limits set "
                "(constraints.du_min / du_max), found None"
            )
        return None
    u = v.array("u_prev", u_prev, (cost.m,))
    tol = _BOX_TOL * np.maximum(1.0, np.abs(u))
    out = (u < cost.u_min - tol) | (u > cost.u_max + tol)
    if np.any(out):
        i = tuple(int(j) for j in np.argwhere(out)[0])
        raise OutOfRangeError(
            f"u_prev: expected the previous input inside the input box [cost.u_min, cost.u_max], found {u[i]:g} "
            f"at index {i}"
        )
    return u
