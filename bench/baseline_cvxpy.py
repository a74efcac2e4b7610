"""Baseline: the paper's whole numerical study written plainly with cvxpy + OSQP.

This is the reference implementation the package's batched code is benchmarked and
cross-checked against. It is written the way a control researcher would write it:
plain Python loops over episodes, applied methods and time steps, and one cvxpy
``Problem`` built afresh for every MPC solve, with the predicted states as cvxpy
variables and the dynamics as equality constraints (not condensed), solved by OSQP at
tight tolerances (``eps_abs = eps_rel = 1e-10``, polishing on, ``max_iter = 10**6``).
The BLR update (eq:S .. eq:Sigma_update), ``W(Sigma)`` (eq:W), ``L(Sigma)`` (eq:L) and the
metrics (eq:St, eq:Gt, eq:Ecr, eq:Morc, ``J_reg``, ``tr Sigma``) are all written here with
numpy, independently of the package.

Study (paper, section "Numerical results"; decisions in docs/decisions.md): double integrator
``Ts = 0.1``, ``sigma_w^2 = 5e-4``, ``Q = diag(10, 1)``, ``R = 1``, ``P = Q``, ``N = 3``,
``T = 100``, ``x_0 = [0.4, 0.1]``, ``|u| <= 10``, biased prior mean, ``Sigma_0 = I_6``,
``alpha = 1``, ``eps = 0.05``, ``E = 20`` episodes; ``theta = vec([A B])`` column-wise,
``Phi = z' kron I_n``. The applied methods "dual", "ce" and "oracle" each run in closed
loop with their own belief (the oracle-applied run updates its belief too, D-ORACLE-BELIEF).
At every step four QPs are solved at the method's own belief: CE (``u_ce``), dual
(``u_dual``), dual at ``(1 + eps) Sigma`` (``u_dual_eps``) and CE with the true model
(``u_oracle``). The dual stage cost includes the ``k = 0`` term (D-STAGE-K0).
Post-learning (D-POST-LEARNING): each episode's final posterior mean of each applied method is
frozen and CE MPC (``alpha = 0``) with it runs ``T`` steps from ``x_0`` on the true
system, without belief updates; the true model is the yardstick.

The one exception to "everything with cvxpy" (the non-convex steps)
-------------------------------------------------------------------
With ``alpha = 1``, ``Sigma_0 = I_6`` and ``sigma_w^2 = 5e-4``, ``W(Sigma_0) = 4000 I`` and
``L(Sigma)`` is indefinite in the first steps, so the dual QP is non-convex and cvxpy
rejects it (not DCP). Whenever the numpy eigenvalues of ``L`` show that it is not positive
definite, the QP is instead condensed with ``dualmpc.qp.condense.condense`` and solved by
``dualmpc.qp.box.solve_box_qp``, which returns the exact global minimiser over the input
box (face enumeration when the condensed Hessian is indefinite, its certified convex
path otherwise). These are the only two package functions used. When ``L`` is positive
definite the problem is convex and goes to cvxpy (``cp.quad_form`` with ``cp.psd_wrap``).
The number of such solves and steps is returned and printed.

Seeding (must match the package so that results can be compared)
----------------------------------------------------------------
Learning episode ``e``: ``rng = np.random.default_rng(np.random.SeedSequence(seed,
spawn_key=(0, e)))`` and ``w = np.sqrt(sigma_w2) * rng.standard_normal((T, n))``; ``w[t]`` is
the noise at step ``t``, the same for every applied method in that episode (common random
numbers). Post-learning episode ``e``: the same with ``spawn_key=(1, e)``, shared by all
four evaluated models.

Usage: ``python bench/baseline_cvxpy.py --episodes 20 --steps 100 --seed 0``; or load the
file by path (``importlib.util.spec_from_file_location``) and call :func:`run_baseline`.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import cvxpy as cp
import numpy as np
import osqp

# the only package imports: the exact solver for the non-convex (L not PD) QPs
from dualmpc.qp.box import solve_box_qp
from dualmpc.qp.condense import condense

# --------------------------------------------------------------------------- paper data
TS = 0.1
A_TRUE = np.array([[1.0, TS], [0.0, 1.0]])
B_TRUE = np.array([[0.5 * TS**2], [TS]])
SIGMA_W2 = 5e-4
Q = np.diag([10.0, 1.0])
R = np.array([[1.0]])
P = Q.copy()
N_HORIZON = 3
X0 = np.array([0.4, 0.1])
U_MAX = 10.0
A0 = A_TRUE + np.array([[0.5, 0.5], [0.0, 0.25]])
B0 = B_TRUE + np.array([[0.1], [0.25]])
N_STATE, N_INPUT = B_TRUE.shape
D = N_STATE + N_INPUT  # size of z = [x; u]
N_PARAM = N_STATE * D  # size of theta
SIGMA0 = np.eye(N_PARAM)

METHODS = ["dual", "ce", "oracle"]
POST_MODELS = ["dual", "ce", "oracle", "true"]

OSQP_OPTS: dict[str, Any] = {
    "eps_abs": 1e-10,
    "eps_rel": 1e-10,
    "max_iter": 1_000_000,
    # OSQP >= 1.0 calls the option "polishing", older versions "polish"
    ("polishing" if int(osqp.__version__.split(".")[0]) >= 1 else "polish"): True,
}
PD_TOL = 1e-12  # L counts as positive definite when lambda_min(L) > PD_TOL * max(1, |lambda|_max)


# --------------------------------------------------------------------------- belief (numpy)
def vec(Theta: np.ndarray) -> np.ndarray:
    """Column-wise vectorisation ``vec([A B])``."""
    return Theta.reshape(-1, order="F")


def mat(theta: np.ndarray) -> np.ndarray:
    """Inverse of :func:`vec`: ``theta`` (p,) -> ``[A B]`` (n, n + m)."""
    return theta.reshape(N_STATE, D, order="F")


def blr_update(
    theta: np.ndarray, Sigma: np.ndarray, z: np.ndarray, x_next: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Covariance-form BLR update (eq:S, eq:K, eq:theta_update, eq:Sigma_update), Sigma symmetrised."""
    Phi = np.kron(z[None, :], np.eye(N_STATE))  # (n, p), Phi = z' kron I_n
    PhiS = Phi @ Sigma  # (n, p)
    Nt = SIGMA_W2 * np.eye(N_STATE) + PhiS @ Phi.T  # eq:S
    K = np.linalg.solve(Nt, PhiS).T  # eq:K: Sigma Phi' N^-1 (N symmetric)
    theta_new = theta + K @ (x_next - Phi @ theta)  # eq:theta_update
    Sigma_new = Sigma - K @ PhiS  # eq:Sigma_update
    return theta_new, 0.5 * (Sigma_new + Sigma_new.T)


def info_weight(Sigma: np.ndarray) -> np.ndarray:
    """``W(Sigma)`` (eq:W): ``[W]_ij = tr(Sigma_ij) / sigma_w^2`` over the n x n blocks."""
    W = np.empty((D, D))
    for i in range(D):
        for j in range(D):
            W[i, j] = np.trace(Sigma[i * N_STATE : (i + 1) * N_STATE, j * N_STATE : (j + 1) * N_STATE])
    return W / SIGMA_W2


def stage_matrix(Sigma: np.ndarray | None, alpha: float) -> np.ndarray:
    """``L(Sigma) = blkdiag(Q, R) - alpha W(Sigma)`` (eq:L); ``blkdiag(Q, R)`` for ``Sigma = None``."""
    L = np.zeros((D, D))
    L[:N_STATE, :N_STATE] = Q
    L[N_STATE:, N_STATE:] = R
    if Sigma is not None and alpha != 0.0:
        L = L - alpha * info_weight(Sigma)
    return 0.5 * (L + L.T)


# --------------------------------------------------------------------------- MPC solves
class MPCSolver:
    """Solves eq:ce_mpc / eq:dual_mpc (one cvxpy problem per call) and keeps counts and timings."""

    def __init__(self) -> None:
        self.n_cvxpy = 0
        self.n_exact = 0
        self.n_exact_indefinite_H = 0
        self.n_inaccurate = 0
        self.t_cvxpy = 0.0
        self.t_exact = 0.0

    @property
    def n_qp(self) -> int:
        return self.n_cvxpy + self.n_exact

    def solve(self, A: np.ndarray, B: np.ndarray, x0: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, bool]:
        """First input ``u_{0|t}`` (m,) of ``min sum_{k<N} z_k' L z_k + x_N' P x_N`` over the box.

        Returns ``(u0, exact)`` where ``exact`` says the QP went to the exact solver (L not PD).
        """
        lam = np.linalg.eigvalsh(L)
        if lam[0] > PD_TOL * max(1.0, float(np.max(np.abs(lam)))):
            return self._solve_cvxpy(A, B, x0, L), False
        return self._solve_exact(A, B, x0, L), True

    def _solve_cvxpy(self, A: np.ndarray, B: np.ndarray, x0: np.ndarray, L: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        X = cp.Variable((N_STATE, N_HORIZON + 1))
        U = cp.Variable((N_INPUT, N_HORIZON))
        Lw = cp.psd_wrap(L)
        cost = 0
        cons = [X[:, 0] == x0]
        for k in range(N_HORIZON):
            cost += cp.quad_form(cp.hstack([X[:, k], U[:, k]]), Lw)
            cons += [X[:, k + 1] == A @ X[:, k] + B @ U[:, k], U[:, k] <= U_MAX, U[:, k] >= -U_MAX]
        cost += cp.quad_form(X[:, N_HORIZON], P)
        prob = cp.Problem(cp.Minimize(cost), cons)
        prob.solve(solver=cp.OSQP, **OSQP_OPTS)
        if prob.status == cp.OPTIMAL_INACCURATE:
            self.n_inaccurate += 1
        elif prob.status != cp.OPTIMAL:
            raise RuntimeError(f"OSQP failed: status {prob.status!r}")
        self.n_cvxpy += 1
        self.t_cvxpy += time.perf_counter() - t0
        return np.array(U.value[:, 0], dtype=float)

    def _solve_exact(self, A: np.ndarray, B: np.ndarray, x0: np.ndarray, L: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        qp = condense(A, B, x0, L, P, N_HORIZON)
        if np.linalg.eigvalsh(qp.H)[0] <= 0.0:
            self.n_exact_indefinite_H += 1
        lb = np.full(N_HORIZON * N_INPUT, -U_MAX)
        sol = solve_box_qp(qp.H, qp.f, lb, -lb)
        self.n_exact += 1
        self.t_exact += time.perf_counter() - t0
        return np.asarray(sol.u, dtype=float)[:N_INPUT]  # inputs stacked time-major: u_0 first


def stage_cost(x: np.ndarray, u: np.ndarray) -> float:
    """``x'Qx + u'Ru`` (eq:ell_reg)."""
    return float(x @ Q @ x + u @ R @ u)


# --------------------------------------------------------------------------- the study
def run_baseline(
    *, episodes: int = 20, steps: int = 100, seed: int = 0, alpha: float = 1.0, eps: float = 0.05, verbose: bool = False
) -> dict[str, Any]:
    """Run the learning phase (Algorithm 1) and the post-learning evaluation.

    Returns
    -------
    dict
        numpy arrays indexed (method, episode, time, ...), methods ordered as ``METHODS``:
        ``x`` (3, E, T+1, 2); ``u``, ``u_ce``, ``u_dual``, ``u_dual_eps``, ``u_oracle`` (3, E, T, 1);
        ``S``, ``G``, ``E_par``, ``M_orc``, ``stage_cost``, ``J_reg`` (3, E, T); ``tr_Sigma`` (3, E, T+1);
        ``theta_hat`` (3, E, T+1, 6); ``Sigma`` (3, E, T+1, 6, 6); ``lambda_min_L`` (3, E, T)
        (of ``L(Sigma_t)``); ``exact_dual`` (3, E, T) (the dual shadow or its ``(1+eps)`` twin went
        to the exact solver); ``post_J`` (4, E) and ``post_stage_cost`` (4, E, T) for models
        ``post_models``; ``methods``; counts ``n_qp``, ``n_qp_cvxpy``, ``n_qp_exact``,
        ``n_qp_exact_indefinite_H``, ``n_qp_inaccurate``, ``n_nonconvex_steps`` (number of
        (method, episode, t) with ``exact_dual``); timings ``wall_time_s``, ``learning_time_s``,
        ``post_time_s``, ``cvxpy_time_s``, ``exact_time_s``.
    """
    t_start = time.perf_counter()
    E, T, n, m, p = episodes, steps, N_STATE, N_INPUT, N_PARAM
    M = len(METHODS)
    theta_true = vec(np.hstack([A_TRUE, B_TRUE]))
    theta_prior = vec(np.hstack([A0, B0]))
    L_ce = stage_matrix(None, 0.0)
    solver = MPCSolver()

    out: dict[str, Any] = {
        "x": np.zeros((M, E, T + 1, n)),
        "theta_hat": np.zeros((M, E, T + 1, p)),
        "Sigma": np.zeros((M, E, T + 1, p, p)),
        "tr_Sigma": np.zeros((M, E, T + 1)),
    }
    for key in ("u", "u_ce", "u_dual", "u_dual_eps", "u_oracle"):
        out[key] = np.zeros((M, E, T, m))
    for key in ("S", "G", "E_par", "M_orc", "stage_cost", "lambda_min_L"):
        out[key] = np.zeros((M, E, T))
    out["exact_dual"] = np.zeros((M, E, T), dtype=bool)

    # ---- learning phase
    for e in range(E):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0, e)))
        w = np.sqrt(SIGMA_W2) * rng.standard_normal((T, n))
        for mi, method in enumerate(METHODS):
            x = X0.copy()
            theta, Sigma = theta_prior.copy(), SIGMA0.copy()
            for t in range(T):
                out["x"][mi, e, t] = x
                out["theta_hat"][mi, e, t] = theta
                out["Sigma"][mi, e, t] = Sigma
                out["tr_Sigma"][mi, e, t] = np.trace(Sigma)
                Theta = mat(theta)
                A_hat, B_hat = Theta[:, :n], Theta[:, n:]
                L = stage_matrix(Sigma, alpha)
                L_eps = stage_matrix((1.0 + eps) * Sigma, alpha)
                u_ce, _ = solver.solve(A_hat, B_hat, x, L_ce)
                u_dual, ex1 = solver.solve(A_hat, B_hat, x, L)
                u_dual_eps, ex2 = solver.solve(A_hat, B_hat, x, L_eps)
                u_orc, _ = solver.solve(A_TRUE, B_TRUE, x, L_ce)
                u = {"dual": u_dual, "ce": u_ce, "oracle": u_orc}[method]

                out["u"][mi, e, t] = u
                out["u_ce"][mi, e, t] = u_ce
                out["u_dual"][mi, e, t] = u_dual
                out["u_dual_eps"][mi, e, t] = u_dual_eps
                out["u_oracle"][mi, e, t] = u_orc
                out["lambda_min_L"][mi, e, t] = np.linalg.eigvalsh(L)[0]
                out["exact_dual"][mi, e, t] = ex1 or ex2
                out["S"][mi, e, t] = np.linalg.norm(u_dual - u_ce)  # eq:St
                out["G"][mi, e, t] = np.linalg.norm(u_dual_eps - u_dual) / (eps * np.linalg.norm(Sigma, "fro"))  # eq:Gt
                out["E_par"][mi, e, t] = np.linalg.norm(Theta - mat(theta_true), "fro")  # eq:Ecr
                out["M_orc"][mi, e, t] = np.linalg.norm(u - u_orc)  # eq:Morc
                out["stage_cost"][mi, e, t] = stage_cost(x, u)

                x_next = A_TRUE @ x + B_TRUE @ u + w[t]  # eq:true_sys
                theta, Sigma = blr_update(theta, Sigma, np.concatenate([x, u]), x_next)
                x = x_next
            out["x"][mi, e, T] = x
            out["theta_hat"][mi, e, T] = theta
            out["Sigma"][mi, e, T] = Sigma
            out["tr_Sigma"][mi, e, T] = np.trace(Sigma)
        if verbose:
            print(f"  learning episode {e + 1}/{E} done ({time.perf_counter() - t_start:.1f} s)")
    out["J_reg"] = np.cumsum(out["stage_cost"], axis=-1)
    t_learn = time.perf_counter() - t_start

    # ---- post-learning evaluation (D-POST-LEARNING): frozen final models, CE (alpha = 0), no updates
    post_stage = np.zeros((len(POST_MODELS), E, T))
    for e in range(E):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1, e)))
        w = np.sqrt(SIGMA_W2) * rng.standard_normal((T, n))
        models = [mat(out["theta_hat"][mi, e, T]) for mi in range(M)] + [np.hstack([A_TRUE, B_TRUE])]
        for j, Theta in enumerate(models):
            A_m, B_m = Theta[:, :n], Theta[:, n:]
            x = X0.copy()
            for t in range(T):
                u, _ = solver.solve(A_m, B_m, x, L_ce)
                post_stage[j, e, t] = stage_cost(x, u)
                x = A_TRUE @ x + B_TRUE @ u + w[t]
        if verbose:
            print(f"  post-learning episode {e + 1}/{E} done ({time.perf_counter() - t_start:.1f} s)")
    out["post_stage_cost"] = post_stage
    out["post_J"] = post_stage.sum(axis=-1)

    out["methods"] = list(METHODS)
    out["post_models"] = list(POST_MODELS)
    out["n_qp"] = solver.n_qp
    out["n_qp_cvxpy"] = solver.n_cvxpy
    out["n_qp_exact"] = solver.n_exact
    out["n_qp_exact_indefinite_H"] = solver.n_exact_indefinite_H
    out["n_qp_inaccurate"] = solver.n_inaccurate
    out["n_nonconvex_steps"] = int(out["exact_dual"].sum())
    out["cvxpy_time_s"] = solver.t_cvxpy
    out["exact_time_s"] = solver.t_exact
    out["learning_time_s"] = t_learn
    out["wall_time_s"] = time.perf_counter() - t_start
    out["post_time_s"] = out["wall_time_s"] - t_learn
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args(argv)
    res = run_baseline(episodes=args.episodes, steps=args.steps, seed=args.seed, verbose=args.verbose)

    print(f"E = {args.episodes}, T = {args.steps}, seed = {args.seed}")
    print(
        f"wall time {res['wall_time_s']:.2f} s (learning {res['learning_time_s']:.2f} s, "
        f"post-learning {res['post_time_s']:.2f} s)"
    )
    print(
        f"QPs: {res['n_qp']} ({res['n_qp_cvxpy']} cvxpy/OSQP, {res['n_qp_exact']} exact); "
        f"wall time per QP {1e3 * res['wall_time_s'] / res['n_qp']:.3f} ms; "
        f"cvxpy build+solve per QP {1e3 * res['cvxpy_time_s'] / max(1, res['n_qp_cvxpy']):.3f} ms"
    )
    print(
        f"non-convex (L(Sigma) not PD) -> exact solver (dualmpc.qp.box.solve_box_qp): {res['n_qp_exact']} QP solves "
        f"({res['n_qp_exact_indefinite_H']} with an indefinite condensed Hessian) at {res['n_nonconvex_steps']} "
        f"(method, episode, step) triples"
    )
    if res["n_qp_inaccurate"]:
        print(f"warning: {res['n_qp_inaccurate']} OSQP solves returned 'optimal_inaccurate'")
    for mi, name in enumerate(res["methods"]):
        J = res["J_reg"][mi, :, -1]
        print(f"final J_reg [{name:>6}]: mean {J.mean():.6f}  std {J.std(ddof=1) if J.size > 1 else 0.0:.6f}")
    for j, name in enumerate(res["post_models"]):
        J = res["post_J"][j]
        print(f"post-learning J [{name:>6} model]: mean {J.mean():.6f}  std {J.std(ddof=1) if J.size > 1 else 0.0:.6f}")


if __name__ == "__main__":
    main()
