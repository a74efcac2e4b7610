"""Compiled (numba) closed loops: the learning phase of Algorithm 1 and the post-learning evaluation.

These mirror the numpy reference implementation (:mod:`dualmpc.study.closed_loop`, :mod:`dualmpc.qp.condense`,
:mod:`dualmpc.model.belief`) operation by operation, but run one (method, episode) pair per iteration of a loop
with no temporary arrays, which is where the speed comes from. Results agree with the reference path to rounding
(tests check 1e-10); they are not bit-identical to it because small linear systems are solved by Cholesky here
and by LU in numpy. The QPs are solved by the algorithm of ``solve_box_qp(backend="numba")``
(:func:`dualmpc._numba.boxqp.qp3` for k = 3, then :func:`dualmpc._numba.boxqp.solve_list` with ``keep``), each
warm-started from its previous step.

Every kernel works on one pair at a time, so the result for a pair does not depend on the batch it is solved
in, on the chunking, or on the number of threads.
"""

# mypy: allow-untyped-defs

from __future__ import annotations

import math

import numpy as np
from numba import njit

from dualmpc._codes import (
    BNB_GAP_TOL,
    BNB_NODE_LIMIT,
    CERTIFY_TOL,
    ERR_BELIEF,
    ERR_NONCONVEX,
    ERR_NONE,
    ERR_TOO_LARGE,
    ERR_UNCERTIFIED,
    I_ALPHA,
    I_EPAR,
    I_G,
    I_GAP_DE,
    I_GAP_DU,
    I_INFO,
    I_INFO_APX,
    I_KKT,
    I_LAM_H,
    I_LAM_HE,
    I_LAM_L,
    I_MORC,
    I_NODES_DE,
    I_NODES_DU,
    I_PATH_DE,
    I_PATH_DU,
    I_S,
    I_STAGE,
    I_STAT_DE,
    I_STAT_DU,
    MAX_ENUM_SIZE,
    PATH_ACTIVE_SET,
    PATH_BNB,
    PD_TOL,
    STATUS_FAILED,
    STATUS_OPTIMAL,
)
from dualmpc._numba.bnb import B_LOWER, B_NODES, N_INFO, bnb_solve
from dualmpc._numba.boxqp import _matvec, _residual, qp3, scratch, solve_list
from dualmpc._numba.condense import apply_f, condense_full, condense_hf, prediction
from dualmpc._numba.linalg import chol, chol_solve, eig_min_max
from dualmpc._numba.specialize import into_fixed_size, renamed


@njit(nogil=True, cache=True, inline=into_fixed_size)
def beyond(x, n, xbound):  # pragma: no cover - compiled
    """Whether the state ``x`` (n,) has an entry beyond ``xbound`` in magnitude or not finite (D-DIVERGENCE)."""
    for i in range(n):
        a = abs(x[i])
        if not a <= xbound or a == math.inf:
            return True
    return False


@njit(nogil=True, cache=True)
def learn_kernel(
    lo,
    hi,
    method_code,
    episode_idx,
    noise,
    A_true,
    B_true,
    Q,
    R,
    P,
    N,
    tag_n,
    tag_m,
    tag_N,
    umin,
    umax,
    s2,
    alpha,
    eps,
    theta0,
    Sigma0,
    x0,
    xbound,
    joseph,
    nonconvex_code,
    clip_fraction,
    node_limit,
    store_belief,
    excite,
    exc_std,
    tsamp,
    xs,
    us,
    uce,
    udu,
    ude,
    uor,
    ths,
    Sigs,
    trS,
    scal,
    final_epar,
    final_theta,
    err,
    div,
):  # pragma: no cover - compiled
    """Algorithm 1 for the (method, episode) pairs ``lo .. hi-1`` of a flat batch, one after another.

    Disjoint pair ranges can run on different threads (nogil); every per-pair array is indexed
    by the pair, ``scal`` (N_SCAL, pairs, T) by the scalar's column first (each one contiguous).

    method_code: 0 dual, 1 CE, 2 oracle (which shadow input is applied), 3 CE + excitation
    (``clip(u_ce + exc_std[t] excite[e, t])``), 4 Thompson sampling (CE MPC with the model
    ``theta + chol(Sigma) tsamp[e, t]``). ``excite`` (E, T, m) and ``tsamp`` (E, T, p) are only
    read for methods 3 and 4 (pass any 3-d arrays otherwise).
    nonconvex_code: 0 global (face enumeration up to MAX_ENUM_SIZE variables, branch and bound with at most
    ``node_limit`` nodes above), 1 raise (err flag), 2 clip alpha.
    ``tag_n, tag_m, tag_N``: empty tuples (sizes read from the arrays and ``N``: one compiled
    version for every size) or tuples of lengths n, m and N, which make the sizes compile-time
    constants. Pass those to :data:`learn_kernel_fixed` (this function under another name, with
    the small helpers inlined): numba compiles it once per size, and its small loops unroll
    (1.6-1.7x faster, the same numbers bit for bit; see dualmpc.study.closed_loop.SPECIALIZE_WORK).
    Writes every output array in place; ``err[pair]`` holds an ERR_* code. A pair whose state at
    some ``t`` has an entry beyond ``xbound`` in magnitude, or not finite, stops there
    (decision D-DIVERGENCE): ``div[pair] = t`` (else -1), the state and belief at ``t`` are written,
    nothing later is (the caller blanks it), and ``final_epar`` / ``final_theta`` are NaN.
    """
    T = noise.shape[1]
    # sizes: compile-time constants when the tags are non-empty tuples (their lengths), else read here
    n = len(tag_n) if len(tag_n) > 0 else A_true.shape[0]
    m = len(tag_m) if len(tag_m) > 0 else B_true.shape[1]
    N = len(tag_N) if len(tag_N) > 0 else N
    d = n + m
    p = n * d
    k = N * m
    pd_tol = PD_TOL
    tol = CERTIFY_TOL
    max_iter = max(10, 2 * k)
    max_enum = MAX_ENUM_SIZE
    # the QPs of a step, as problems q of one batch (the box-QP solver indexes problems): 0 CE, 1 dual at Sigma,
    # 2 dual at (1 + eps) Sigma, 3 oracle, 4 Thompson sampling; the dual ones decide convexity by the eigenvalues
    # (their lambda_min is reported) and, with nonconvex = "raise", flag a non-convex QP
    lb = np.empty((5, k))
    ub = np.empty((5, k))
    for q in range(5):
        for kk in range(N):
            for c in range(m):
                lb[q, kk * m + c] = umin[c]
                ub[q, kk * m + c] = umax[c]
    theta_star = np.empty(p)
    for j in range(d):
        for i in range(n):
            theta_star[j * n + i] = A_true[i, j] if j < n else B_true[i, j - n]
    Mst = np.zeros((d, d))
    for i in range(n):
        for j in range(n):
            Mst[i, j] = Q[i, j]
    for i in range(m):
        for j in range(m):
            Mst[n + i, n + j] = R[i, j]
    for pr in range(lo, hi):
        e = episode_idx[pr]
        meth = method_code[pr]
        W = np.empty(k * k)  # scratch of the eigenvalues (Jacobi rotations)
        S = scratch(k)  # of the QP solver; its outputs, per QP
        Hq = np.empty((5, k, k))
        fq = np.empty((5, k))
        uq = np.empty((5, k))
        stq = np.zeros((5, k), dtype=np.int8)  # warm starts
        objs, kkts, lams = np.empty(5), np.empty(5), np.empty(5)
        stas, pas, codes = np.empty(5, dtype=np.int8), np.empty(5, dtype=np.int8), np.empty(5, dtype=np.int8)
        its = np.empty(5, dtype=np.int32)
        todo = np.empty(5, dtype=np.int64)  # QPs left to the general solver: CE, oracle, Thompson ...
        todo_lam = np.empty(2, dtype=np.int64)  # ... and the dual ones
        ubb, hub, binfo = np.empty(k), np.empty(k), np.empty(N_INFO)  # of the branch and bound
        x = x0.copy()
        th = theta0.copy()
        Sig = Sigma0.copy()
        A = np.empty((n, n))
        B = np.empty((n, m))
        Om = np.empty((N + 1, n, n))
        Ga = np.empty((N + 1, n, k))
        Om_o = np.empty((N + 1, n, n))
        Ga_o = np.empty((N + 1, n, k))
        Ox = np.empty((N + 1, n))
        Hce = Hq[0]
        fce = fq[0]
        Hw = np.empty((k, k))
        fw = np.empty(k)
        T13 = np.empty((1, k, k))
        T1 = T13[0]
        Yc = np.empty((n + 1, max(k, n)))
        Wm = np.empty((d, d))
        Lm3 = np.empty((1, d, d))
        Lm = Lm3[0]
        Wd = np.empty(d * d)
        Zp = np.zeros((n, n))
        u_ce = uq[0]
        u_du = uq[1]
        u_de = uq[2]
        u_or = uq[3]
        u_ts = uq[4]
        z = np.empty(d)
        SPt = np.empty((p, n))
        Nm = np.empty((n, n))
        Ln = np.empty((n, n))
        K = np.empty((p, n))
        col = np.empty(n)
        sol = np.empty(n)
        innov = np.empty(n)
        IKP = np.empty((p, p))
        Tmp = np.empty((p, p))
        Wp = np.empty((k, k))
        Cc = np.empty((k, k))
        # Thompson sampling (method 4): the sampled model and its QP
        Cs = np.empty((p, p))
        ths_ = np.empty(p)
        A_s = np.empty((n, n))
        B_s = np.empty((n, m))
        Om_s = np.empty((N + 1, n, n))
        Ga_s = np.empty((N + 1, n, k))
        prediction(A_true, B_true, n, m, N, Om_o, Ga_o)
        # the oracle's QP (true model): H once per pair, f = F_or x per step
        F_or = np.empty((k, n))
        condense_hf(Om_o, Ga_o, Mst, P, n, m, N, Hq[3], F_or, T1, np.empty((n, k)), np.empty((n, n)))
        err[pr] = ERR_NONE
        div[pr] = -1
        for t in range(T):
            for i in range(n):
                xs[pr, t, i] = x[i]
            if store_belief:
                for i in range(p):
                    ths[pr, t, i] = th[i]
                    for j in range(p):
                        Sigs[pr, t, i, j] = Sig[i, j]
            tr = 0.0
            for i in range(p):
                tr += Sig[i, i]
            trS[pr, t] = tr
            if beyond(x, n, xbound):
                div[pr] = t
                break
            # model estimate mat(theta)
            for j in range(d):
                for i in range(n):
                    if j < n:
                        A[i, j] = th[j * n + i]
                    else:
                        B[i, j - n] = th[j * n + i]
            prediction(A, B, n, m, N, Om, Ga)
            # W(Sigma) (eq:W)
            for a in range(d):
                for b in range(d):
                    s = 0.0
                    for i in range(n):
                        s += Sig[a * n + i, b * n + i]
                    Wm[a, b] = s / s2
            condense_full(Om, Ga, x, Mst, P, n, m, N, Hce, fce, True, Ox, T1, Yc)
            condense_full(Om, Ga, x, Wm, Zp, n, m, N, Hw, fw, False, Ox, T1, Yc)
            a_eff = alpha
            a_eps = alpha  # the (clipped) alpha of the policy at (1 + eps) Sigma
            if nonconvex_code == 2 and alpha > 0.0:
                # largest alpha with H_ce - alpha H_w > 0: 1 / lambda_max(C^-1 H_w C^-T), H_ce = C C'
                chol(Hce, k, Cc, 0.0)
                for c2 in range(k):
                    # columns of C^-1 H_w
                    for i in range(k):
                        s = Hw[i, c2]
                        for q in range(i):
                            s -= Cc[i, q] * T1[q, c2]
                        T1[i, c2] = s / Cc[i, i]
                for r in range(k):
                    for i in range(k):
                        s = T1[r, i]
                        for q in range(i):
                            s -= Cc[i, q] * Wp[r, q]
                        Wp[r, i] = s / Cc[i, i]
                for i in range(k):
                    for j in range(k):
                        T1[i, j] = 0.5 * (Wp[i, j] + Wp[j, i])
                _lo, lmax = eig_min_max(T13, 0, k, W)
                if lmax > 0.0:
                    a_eff = min(alpha, clip_fraction / lmax)
                    # the dual policy at (1 + eps) Sigma clips again: its H_w is (1 + eps) H_w
                    a_eps = min(alpha, clip_fraction / ((1.0 + eps) * lmax))
            scal[I_ALPHA, pr, t] = a_eff
            for a in range(d):
                for b in range(d):
                    Lm[a, b] = Mst[a, b] - a_eff * Wm[a, b]
            lamL, _hi = eig_min_max(Lm3, 0, d, Wd)
            scal[I_LAM_L, pr, t] = lamL
            # the dual QPs at Sigma and at (1 + eps) Sigma: W scales linearly
            ae = a_eps * (1.0 + eps)
            for i in range(k):
                fq[1, i] = fce[i] - a_eff * fw[i]
                fq[2, i] = fce[i] - ae * fw[i]
                for j in range(k):
                    Hq[1, i, j] = Hce[i, j] - a_eff * Hw[i, j]
                    Hq[2, i, j] = Hce[i, j] - ae * Hw[i, j]
            apply_f(F_or, x, k, n, fq[3])  # the oracle's (its H in Hq[3], once per pair)
            nq = 4
            sampled = False
            if meth == 4:
                # a model drawn from the posterior: theta + C xi with Sigma = C C'
                sampled = chol(Sig, p, Cs, 0.0)
                if sampled:
                    nq = 5
                    for i in range(p):
                        sv = th[i]
                        for q in range(i + 1):
                            sv += Cs[i, q] * tsamp[e, t, q]
                        ths_[i] = sv
                    for j in range(d):
                        for i in range(n):
                            if j < n:
                                A_s[i, j] = ths_[j * n + i]
                            else:
                                B_s[i, j - n] = ths_[j * n + i]
                    prediction(A_s, B_s, n, m, N, Om_s, Ga_s)
                    condense_full(Om_s, Ga_s, x, Mst, P, n, m, N, Hq[4], fq[4], True, Ox, T1, Yc)
            # the shadow QPs, each warm-started from its previous step: k = 3 on the straight-line path first, the
            # rest by the general solver (one call for the dual ones, one for the others)
            n_todo = 0
            n_lam = 0
            for q in range(nq):
                dual = q == 1 or q == 2
                ok = False
                if k == 3:
                    ok, it, r, lv, v0, v1, v2, _u0, _u1, _u2 = qp3(
                        Hq, fq, lb, ub, q, stq[q, 0], stq[q, 1], stq[q, 2], pd_tol, tol, max_iter, dual, W
                    )
                if ok:
                    uq[q, 0] = v0
                    uq[q, 1] = v1
                    uq[q, 2] = v2
                    stq[q, 0] = -1 if v0 <= lb[q, 0] else (1 if v0 >= ub[q, 0] else 0)
                    stq[q, 1] = -1 if v1 <= lb[q, 1] else (1 if v1 >= ub[q, 1] else 0)
                    stq[q, 2] = -1 if v2 <= lb[q, 2] else (1 if v2 >= ub[q, 2] else 0)
                    stas[q] = STATUS_OPTIMAL
                    pas[q] = PATH_ACTIVE_SET
                    kkts[q] = r
                    lams[q] = lv
                    codes[q] = ERR_NONE
                elif dual:
                    todo_lam[n_lam] = q
                    n_lam += 1
                else:
                    todo[n_todo] = q
                    n_todo += 1
            if n_todo:
                solve_list(
                    Hq, fq, lb, ub, stq, True, todo, n_todo, S, pd_tol, tol, max_iter, max_enum, False, False, False,
                    True, uq, objs, stas, pas, kkts, lams, its, codes, stq,
                )  # fmt: skip
            if n_lam:
                solve_list(
                    Hq, fq, lb, ub, stq, True, todo_lam, n_lam, S, pd_tol, tol, max_iter, max_enum, True,
                    nonconvex_code == 1, False, True, uq, objs, stas, pas, kkts, lams, its, codes, stq,
                )  # fmt: skip
            for q in range(nq):
                # a non-convex QP above the enumeration size (the dual ones; the others only when ill-conditioned
                # enough to fail the convexity test): branch and bound, the dual ones' gap and nodes recorded
                gq = 0.0
                nq_ = 0.0
                if codes[q] == ERR_TOO_LARGE:
                    st_ = bnb_solve(Hq[q], fq[q], lb[q], ub[q], BNB_GAP_TOL, node_limit, pd_tol, tol, ubb, binfo)
                    for i in range(k):
                        uq[q, i] = ubb[i]
                        stq[q, i] = -1 if ubb[i] <= lb[q, i] else (1 if ubb[i] >= ub[q, i] else 0)
                    _matvec(Hq, q, k, ubb, hub)
                    r = _residual(fq, lb, ub, q, k, ubb, hub)
                    Jq = 0.0
                    for i in range(k):
                        Jq += ubb[i] * (0.5 * hub[i] + fq[q, i])
                    kkts[q] = r
                    stas[q] = st_ if r <= tol else STATUS_FAILED
                    pas[q] = PATH_BNB
                    codes[q] = ERR_NONE
                    gq = max(0.0, (Jq - min(binfo[B_LOWER], Jq)) / max(1.0, abs(Jq)))
                    nq_ = binfo[B_NODES]
                if q == 1 or q == 2:
                    scal[I_STAT_DU if q == 1 else I_STAT_DE, pr, t] = stas[q]
                    scal[I_GAP_DU if q == 1 else I_GAP_DE, pr, t] = gq
                    scal[I_NODES_DU if q == 1 else I_NODES_DE, pr, t] = nq_
            # their residuals and errors, in the order CE, dual, dual at (1 + eps) Sigma, oracle, Thompson
            kmax = kkts[0]
            if stas[0] == STATUS_FAILED:
                err[pr] = ERR_UNCERTIFIED
            for q in range(1, 3):
                scal[I_LAM_H if q == 1 else I_LAM_HE, pr, t] = lams[q]
                scal[I_PATH_DU if q == 1 else I_PATH_DE, pr, t] = pas[q]
                kmax = max(kmax, kkts[q])
                if codes[q] == ERR_NONCONVEX:
                    err[pr] = ERR_NONCONVEX
                elif codes[q] == ERR_TOO_LARGE:
                    err[pr] = ERR_TOO_LARGE
                elif stas[q] == STATUS_FAILED:
                    err[pr] = ERR_UNCERTIFIED
            kmax = max(kmax, kkts[3])
            if stas[3] == STATUS_FAILED:
                err[pr] = ERR_UNCERTIFIED
            if meth == 4:
                if not sampled:
                    err[pr] = ERR_BELIEF
                    break
                kmax = max(kmax, kkts[4])
                if stas[4] == STATUS_FAILED:
                    err[pr] = ERR_UNCERTIFIED
            scal[I_KKT, pr, t] = kmax
            # record shadow inputs and metrics
            sS = 0.0
            sG = 0.0
            sM = 0.0
            for c2 in range(m):
                uce[pr, t, c2] = u_ce[c2]
                udu[pr, t, c2] = u_du[c2]
                ude[pr, t, c2] = u_de[c2]
                uor[pr, t, c2] = u_or[c2]
                if meth == 0:
                    ua = u_du[c2]
                elif meth == 1:
                    ua = u_ce[c2]
                elif meth == 2:
                    ua = u_or[c2]
                elif meth == 3:
                    ua = min(max(u_ce[c2] + exc_std[t] * excite[e, t, c2], umin[c2]), umax[c2])
                else:
                    ua = u_ts[c2]
                us[pr, t, c2] = ua
                z[n + c2] = ua
                sS += (u_du[c2] - u_ce[c2]) ** 2
                sG += (u_de[c2] - u_du[c2]) ** 2
                sM += (ua - u_or[c2]) ** 2
            for i in range(n):
                z[i] = x[i]
            fro = 0.0
            for i in range(p):
                for j in range(p):
                    fro += Sig[i, j] * Sig[i, j]
            scal[I_S, pr, t] = math.sqrt(sS)
            scal[I_G, pr, t] = math.sqrt(sG) / (eps * math.sqrt(fro))
            scal[I_MORC, pr, t] = math.sqrt(sM)
            ep = 0.0
            for i in range(p):
                ep += (th[i] - theta_star[i]) ** 2
            scal[I_EPAR, pr, t] = math.sqrt(ep)
            stg = 0.0
            for i in range(n):
                for j in range(n):
                    stg += x[i] * Q[i, j] * x[j]
            for i in range(m):
                for j in range(m):
                    stg += z[n + i] * R[i, j] * z[n + j]
            scal[I_STAGE, pr, t] = stg
            apx = 0.0
            for a in range(d):
                for b in range(d):
                    apx += z[a] * Wm[a, b] * z[b]
            scal[I_INFO_APX, pr, t] = apx
            # belief update (eq:S .. eq:Sigma_update): SPt = Sigma Phi', N = s2 I + Phi SPt
            for a in range(p):
                for kk in range(n):
                    s = 0.0
                    for j in range(d):
                        s += Sig[a, j * n + kk] * z[j]
                    SPt[a, kk] = s
            for i in range(n):
                for kk in range(n):
                    s = 0.0
                    for j in range(d):
                        s += z[j] * SPt[j * n + i, kk]
                    Nm[i, kk] = s
            for i in range(n):
                for kk in range(n):
                    Tmp[i, kk] = 0.5 * (Nm[i, kk] + Nm[kk, i]) + (s2 if i == kk else 0.0)
            for i in range(n):
                for kk in range(n):
                    Nm[i, kk] = Tmp[i, kk]
            if not chol(Nm, n, Ln, 0.0):
                err[pr] = ERR_BELIEF
                break
            logdet = 0.0
            for i in range(n):
                logdet += 2.0 * math.log(Ln[i, i])
            scal[I_INFO, pr, t] = logdet - n * math.log(s2)
            # K = SPt N^{-1}: solve N K' = SPt' row by row
            for a in range(p):
                for kk in range(n):
                    col[kk] = SPt[a, kk]
                chol_solve(Ln, n, col, sol)
                for kk in range(n):
                    K[a, kk] = sol[kk]
            # next state
            for i in range(n):
                s = noise[e, t, i]
                for j in range(n):
                    s += A_true[i, j] * x[j]
                for j in range(m):
                    s += B_true[i, j] * z[n + j]
                innov[i] = s
            for i in range(n):
                x[i] = innov[i]
            # innovation x_{t+1} - Phi theta = x_{t+1} - Theta z
            for i in range(n):
                s = x[i]
                for j in range(d):
                    s -= th[j * n + i] * z[j]
                innov[i] = s
            for a in range(p):
                s = 0.0
                for kk in range(n):
                    s += K[a, kk] * innov[kk]
                th[a] += s
            if not joseph:
                for a in range(p):
                    for b in range(p):
                        s = 0.0
                        for kk in range(n):
                            s += K[a, kk] * SPt[b, kk]
                        Tmp[a, b] = Sig[a, b] - s
            else:
                # (I - K Phi) Sigma (I - K Phi)' + s2 K K', with (K Phi)[a, j n + i] = K[a, i] z_j
                for a in range(p):
                    for j in range(d):
                        for i in range(n):
                            IKP[a, j * n + i] = (1.0 if a == j * n + i else 0.0) - K[a, i] * z[j]
                for a in range(p):
                    for b in range(p):
                        s = 0.0
                        for q in range(p):
                            s += IKP[a, q] * Sig[q, b]
                        Tmp[a, b] = s
                for a in range(p):
                    for b in range(p):
                        s = 0.0
                        for q in range(p):
                            s += Tmp[a, q] * IKP[b, q]
                        for kk in range(n):
                            s += s2 * K[a, kk] * K[b, kk]
                        Sig[a, b] = s
                for a in range(p):
                    for b in range(p):
                        Tmp[a, b] = Sig[a, b]
            for a in range(p):
                for b in range(p):
                    Sig[a, b] = 0.5 * (Tmp[a, b] + Tmp[b, a])
        if div[pr] >= 0:
            final_epar[pr] = np.nan
            for i in range(p):
                final_theta[pr, i] = np.nan
            continue
        for i in range(n):
            xs[pr, T, i] = x[i]
        tr = 0.0
        for i in range(p):
            tr += Sig[i, i]
        trS[pr, T] = tr
        if store_belief:
            for i in range(p):
                ths[pr, T, i] = th[i]
                for j in range(p):
                    Sigs[pr, T, i, j] = Sig[i, j]
        if beyond(x, n, xbound):
            div[pr] = T
            final_epar[pr] = np.nan
            for i in range(p):
                final_theta[pr, i] = np.nan
            continue
        ep = 0.0
        for i in range(p):
            ep += (th[i] - theta_star[i]) ** 2
            final_theta[pr, i] = th[i]
        final_epar[pr] = math.sqrt(ep)


learn_kernel_fixed = njit(nogil=True, cache=True)(renamed(learn_kernel.py_func, "learn_kernel_fixed"))
""":func:`learn_kernel` with the small helpers inlined, for size tags that are non-empty tuples."""


@njit(nogil=True, cache=True)
def post_kernel(
    lo,
    hi,
    A_models,
    B_models,
    episode_idx,
    noise,
    A_true,
    B_true,
    Q,
    R,
    P,
    N,
    tag_n,
    tag_m,
    tag_N,
    umin,
    umax,
    xbound,
    xs,
    us,
    stage,
    err,
    div,
):  # pragma: no cover - compiled
    """Post-learning closed loop: CE MPC with frozen models, (model, episode) pairs ``lo .. hi-1``.

    ``tag_n, tag_m, tag_N`` as in :func:`learn_kernel` (:data:`post_kernel_fixed` for fixed sizes);
    ``xbound`` and ``div`` as there (a stopped pair's later entries are not written).
    """
    T = noise.shape[1]
    n = len(tag_n) if len(tag_n) > 0 else A_true.shape[0]
    m = len(tag_m) if len(tag_m) > 0 else B_true.shape[1]
    N = len(tag_N) if len(tag_N) > 0 else N
    d = n + m
    k = N * m
    lb = np.empty((1, k))  # the QPs' bounds, as problem 0 of a batch (the box-QP solver indexes problems)
    ub = np.empty((1, k))
    for kk in range(N):
        for c in range(m):
            lb[0, kk * m + c] = umin[c]
            ub[0, kk * m + c] = umax[c]
    Mst = np.zeros((d, d))
    for i in range(n):
        for j in range(n):
            Mst[i, j] = Q[i, j]
    for i in range(m):
        for j in range(m):
            Mst[n + i, n + j] = R[i, j]
    for pr in range(lo, hi):
        e = episode_idx[pr]
        W = np.empty(k * k)  # scratch of the eigenvalues (Jacobi rotations)
        S = scratch(k)  # of the QP solver, and its outputs
        todo = np.zeros(1, dtype=np.int64)
        obj, kkt, lam = np.empty(1), np.empty(1), np.empty(1)
        sta, pa, code = np.empty(1, dtype=np.int8), np.empty(1, dtype=np.int8), np.empty(1, dtype=np.int8)
        its = np.empty(1, dtype=np.int32)
        Om = np.empty((N + 1, n, n))
        Ga = np.empty((N + 1, n, k))
        H3 = np.empty((1, k, k))
        H = H3[0]
        F = np.empty((k, n))
        f2 = np.empty((1, k))
        f = f2[0]
        u2 = np.empty((1, k))
        u = u2[0]
        hub, binfo = np.empty(k), np.empty(N_INFO)  # of the branch and bound (an ill-conditioned QP)
        st = np.zeros((1, k), dtype=np.int8)
        x = np.empty(n)
        xn = np.empty(n)
        prediction(A_models[pr], B_models[pr], n, m, N, Om, Ga)
        # the model is frozen: H once per pair, f = F x per step
        condense_hf(Om, Ga, Mst, P, n, m, N, H, F, np.empty((k, k)), np.empty((n, k)), np.empty((n, n)))
        for i in range(n):
            x[i] = xs[pr, 0, i]
        err[pr] = ERR_NONE
        div[pr] = -1
        for t in range(T):
            for i in range(n):
                xs[pr, t, i] = x[i]
            if beyond(x, n, xbound):
                div[pr] = t
                break
            apply_f(F, x, k, n, f)
            # warm-started from the previous step: k = 3 on the straight-line path first, else the general solver
            ok = False
            if k == 3:
                ok, it, r, lv, v0, v1, v2, _u0, _u1, _u2 = qp3(
                    H3, f2, lb, ub, 0, st[0, 0], st[0, 1], st[0, 2], PD_TOL, CERTIFY_TOL, max(10, 2 * k), False, W
                )
            if ok:
                u[0] = v0
                u[1] = v1
                u[2] = v2
                st[0, 0] = -1 if v0 <= lb[0, 0] else (1 if v0 >= ub[0, 0] else 0)
                st[0, 1] = -1 if v1 <= lb[0, 1] else (1 if v1 >= ub[0, 1] else 0)
                st[0, 2] = -1 if v2 <= lb[0, 2] else (1 if v2 >= ub[0, 2] else 0)
            else:
                solve_list(
                    H3, f2, lb, ub, st, True, todo, 1, S, PD_TOL, CERTIFY_TOL, max(10, 2 * k), MAX_ENUM_SIZE, False,
                    False, False, True, u2, obj, sta, pa, kkt, lam, its, code, st,
                )  # fmt: skip
                if code[0] == ERR_TOO_LARGE:  # too ill-conditioned for the convexity test: as solve_box_qp does
                    sta[0] = bnb_solve(
                        H3[0], f2[0], lb[0], ub[0], BNB_GAP_TOL, BNB_NODE_LIMIT, PD_TOL, CERTIFY_TOL, u, binfo
                    )
                    _matvec(H3, 0, k, u, hub)
                    if not _residual(f2, lb, ub, 0, k, u, hub) <= CERTIFY_TOL:
                        sta[0] = STATUS_FAILED
                    for i in range(k):
                        st[0, i] = -1 if u[i] <= lb[0, i] else (1 if u[i] >= ub[0, i] else 0)
                    code[0] = ERR_NONE
                if sta[0] == STATUS_FAILED:
                    err[pr] = ERR_UNCERTIFIED
            stg = 0.0
            for i in range(n):
                for j in range(n):
                    stg += x[i] * Q[i, j] * x[j]
            for i in range(m):
                us[pr, t, i] = u[i]
                for j in range(m):
                    stg += u[i] * R[i, j] * u[j]
            stage[pr, t] = stg
            for i in range(n):
                s = noise[e, t, i]
                for j in range(n):
                    s += A_true[i, j] * x[j]
                for j in range(m):
                    s += B_true[i, j] * u[j]
                xn[i] = s
            for i in range(n):
                x[i] = xn[i]
        if div[pr] >= 0:
            continue
        for i in range(n):
            xs[pr, T, i] = x[i]
        if beyond(x, n, xbound):
            div[pr] = T


post_kernel_fixed = njit(nogil=True, cache=True)(renamed(post_kernel.py_func, "post_kernel_fixed"))
""":func:`post_kernel` with the small helpers inlined, for size tags that are non-empty tuples."""
