"""The one definition of every integer code, array slot and default tolerance shared by the solvers.

The numpy reference path, the compiled kernels (:mod:`dualmpc._numba`) and the public API all read
these names; nothing else defines them. This module imports nothing, so every layer may use it.
"""

from __future__ import annotations

# ----------------------------------------------------------------------------------------------------------------------
# box-QP solution status and path
STATUS_OPTIMAL = 0
"""Convex problem, KKT conditions certified to ``tol``: the unique global minimiser."""
STATUS_GLOBAL = 1
"""Non-convex (or forced) problem solved by face enumeration: a global minimiser, KKT certified."""
STATUS_GAP = 2
"""Non-convex problem, branch and bound stopped at its node limit: the best point found (a certified KKT point), with
a lower bound on the global minimum that is further from it than the gap tolerance."""
STATUS_INFEASIBLE = 3
"""General-inequality QP (:func:`dualmpc.qp.dense.solve_qp`): no feasible point; a Farkas certificate was found and
checked (:func:`dualmpc.qp.dense.farkas_residual`). The other status codes are the box solver's."""
STATUS_FAILED = -1
"""No certified solution (only returned with ``on_failure="flag"``)."""
STATUS_NAMES = {
    STATUS_OPTIMAL: "optimal",
    STATUS_GLOBAL: "global",
    STATUS_GAP: "gap",
    STATUS_INFEASIBLE: "infeasible",
    STATUS_FAILED: "failed",
}

PATH_ACTIVE_SET = 0
"""Convex path: primal-dual active-set iteration."""
PATH_FALLBACK = 1
"""Convex path: primal active-set method with Bland's rule (problems the first path left unsettled)."""
PATH_ENUMERATION = 2
"""Exact face enumeration (non-convex problems, or ``method="enumerate"``)."""
PATH_BNB = 3
"""Non-convex problems above the enumeration size (or ``method="bnb"``): branch and bound (decision D-GLOBAL-BNB)."""
NONCONVEX_PATHS = (PATH_ENUMERATION, PATH_BNB)
"""The paths of the non-convex problems (a study's dual QP is non-convex at a step when its path is one of them)."""
PATH_NAMES = {
    PATH_ACTIVE_SET: "active_set",
    PATH_FALLBACK: "fallback",
    PATH_ENUMERATION: "enumeration",
    PATH_BNB: "bnb",
}

# ----------------------------------------------------------------------------------------------------------------------
# general-inequality QP (dualmpc.qp.dense): solution status and path
QP_PATH_DUAL = 0
"""Convex path: the dual active-set method of Goldfarb and Idnani."""
QP_PATH_NAMES = {QP_PATH_DUAL: "dual_active_set", PATH_BNB: "bnb"}
"""Names of the QP path codes."""

QP_DEP_TOL = 1e-10
"""A constraint counts as linearly dependent on the working set when ``|J_2' n| <= QP_DEP_TOL * |J' n|``."""
QP_VIOL_TOL = 1e-13
"""A constraint ``a'U <= c`` counts as violated when ``a'U - c > QP_VIOL_TOL * (1 + |c| + max|a| max|U|)``."""
QP_FARKAS_GAP_TOL = 1e-10
"""An infeasibility certificate counts when its relative value is below ``-QP_FARKAS_GAP_TOL``."""

# slots of the float64 work array of the compiled single-problem QP solver (dualmpc._numba.dense)
QW_TOL = 0
QW_PD_TOL = 1
QW_MAX_ITER = 2
QW_WARM = 3
"""1: start from the working set in ``active`` (every solve resets it to 0); 0: cold start."""
QW_K = 4
QW_M = 5
QW_STATUS = 6
QW_ITERS = 7
QW_KKT = 8
QW_OBJECTIVE = 9
QW_FARKAS_RES = 10
QW_FARKAS_GAP = 11
QW_LAM_PIVOT = 12
"""The smallest Cholesky pivot of ``H`` relative to ``max(1, max|H|)`` (the convexity test)."""
QW_SCRATCH = 16

# ----------------------------------------------------------------------------------------------------------------------
# default tolerances and limits
CERTIFY_TOL = 1e-10
"""A solution is certified when its relative KKT residual is at most this (decision D-CERTIFIED)."""
PD_TOL = 1e-12
"""A Hessian counts as positive definite when its smallest eigenvalue exceeds this."""
FEAS_TOL = 1e-9
"""Feasibility slack of a face's stationary point in the exact enumeration."""
MAX_ENUM_SIZE = 12
"""Default largest number of variables of the exact non-convex enumeration (3^k faces)."""
MAX_ENUM_SIZE_LIMIT = 16
"""Largest ``max_enum_size`` a caller may ask for."""
BNB_GAP_TOL = 1e-9
"""Branch and bound proves a point globally optimal when ``upper - lower <= BNB_GAP_TOL * max(1, |upper|)``."""
BNB_NODE_LIMIT = 200_000
"""Default largest number of nodes branch and bound processes per problem before it stops with status gap."""
BNB_DIRECTIONS_MAX = 3
"""Branch and bound branches on the concave eigen-directions of ``H`` when it has at most this many negative
eigenvalues, else on the variables (decision D-GLOBAL-BNB)."""
BNB_FIRST_NODES = 20000
"""Node budget of the direction search when it is the first of the two searches of a non-convex QP with rows (at
most ``node_limit``): when it stops there, the variable search runs with the whole ``node_limit``
(``dualmpc._numba.bnb_rows.bnb_rows_solve``)."""
BNB_DELTA_REL = 1e-10
"""The smallest eigenvalue of a branch-and-bound relaxation's Hessian, relative to ``max(1, max|H_FF|)``: keeps the
relaxation strictly convex (its own solver needs that) at a cost of at most ``BNB_DELTA_REL / 8`` times the squared
widths in the bound."""
DIVERGENCE_BOUND = 1e6
"""Default bound on ``max_i |x_t[i]|``: an episode whose state exceeds it (or is not finite) is stopped as diverged.

Decision D-DIVERGENCE. An absolute bound in the state's own units (``study.divergence_bound``): a million times
the paper's states (within 1; noise standard deviation 0.022), where a stage cost is 1e12 and one episode would
swamp any mean over episodes, and far below where the arithmetic breaks (without a bound, an unstable test system
fails once its state passes about 1e152, when the stage costs and QP data overflow).
"""
DIVERGED_NOT_RUN = -2
"""``post_diverged_step`` of a post-learning episode that was not run: its learning episode diverged."""

# ----------------------------------------------------------------------------------------------------------------------
# per-problem error codes of the compiled solvers and kernels
ERR_NONE = 0
ERR_NONCONVEX = 1
"""``nonconvex = "raise"`` met a non-convex QP."""
ERR_UNCERTIFIED = 2
"""A QP failed its certificate."""
ERR_TOO_LARGE = 3
"""A non-convex QP above the enumeration size limit."""
ERR_BELIEF = 4
"""The innovation covariance was not positive definite."""
ERR_INFINITE_BOUND = 5
"""A non-convex QP with an infinite bound (it may be unbounded)."""
ERR_SHAPE_H = -1
"""An argument of the single-problem solver does not have the workspace's size (H, f, lb, ub, out)."""
ERR_SHAPE_F = -2
ERR_SHAPE_LB = -3
ERR_SHAPE_UB = -4
ERR_SHAPE_OUT = -5
ERR_INVALID = -6
"""H or f not finite, a bound NaN, lb > ub or an empty box (nothing solved)."""
ERR_SHAPE_G = -7
"""An argument of the single-problem QP solver (``dualmpc._numba.dense.dense_single``) does not have the
workspace's size: G, h."""
ERR_SHAPE_RHS = -8

# bits of the summary a compiled batch block returns
FLAG_NONCONVEX = 1
FLAG_TOO_LARGE = 2
FLAG_FAILED = 4

# ----------------------------------------------------------------------------------------------------------------------
# slots of the float64 work array of the single-problem solver: options (set once), results (of the last solve), scratch
W_PD_TOL = 0
W_TOL = 1
W_MAX_ITER = 2
W_MAX_ENUM = 3
W_WANT_LAM = 4
W_NONCONVEX_RAISE = 5
W_WARM = 6
"""1: start from the active set in the work array (every solve resets it to 0); 0: cold start (all free)."""
W_K = 7
W_STATUS = 8
W_PATH = 9
W_KKT = 10
W_LAM = 11
W_ITERS = 12
W_OBJECTIVE = 13
W_SCRATCH = 16

# ----------------------------------------------------------------------------------------------------------------------
# per-step scalar outputs of the closed-loop kernel (first axis of its `scal` array)
I_S = 0
I_G = 1
I_EPAR = 2
I_MORC = 3
I_STAGE = 4
I_INFO = 5
I_INFO_APX = 6
I_LAM_L = 7
I_LAM_H = 8
I_LAM_HE = 9
I_KKT = 10
I_PATH_DU = 11
I_PATH_DE = 12
I_ALPHA = 13
I_STAT_DU = 14
I_STAT_DE = 15
I_GAP_DU = 16
I_GAP_DE = 17
I_NODES_DU = 18
I_NODES_DE = 19
N_SCAL = 20

# ----------------------------------------------------------------------------------------------------------------------
# applied methods and non-convexity options as the compiled kernels number them
METHOD_CODES = {"dual": 0, "ce": 1, "oracle": 2, "ce_excite": 3, "thompson": 4}
NONCONVEX_CODES = {"global": 0, "raise": 1, "clip": 2}
