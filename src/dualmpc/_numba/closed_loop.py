"""Compiled (numba) closed loops: the learning phase of Algorithm 1 and the post-learning evaluation.

These mirror the numpy reference implementation (:mod:`dualmpc.study.closed_loop`, :mod:`dualmpc.qp.condense`,
:mod:`dualmpc.model.belief`) operation by operation, but run one (method, episode) pair per iteration of a loop
with no temporary arrays, which is where the speed comes from. Results agree with the reference path to rounding
(tests check 1e-10); they are not bit-identical to it because small linear systems are solved by Cholesky here
and by LU in numpy. The QPs are solved by :func:`dualmpc._numba.boxqp.solve_warm`, the algorithm of
``solve_box_qp(backend="numba")``, warm-started from the previous step's active set.

Every kernel works on one pair at a time, so the result for a pair does not depend on the batch it is solved
in, on the chunking, or on the number of threads.
"""

# mypy: allow-untyped-defs

from __future__ import annotations

import math

import numpy as np
from numba import njit

from dualmpc._codes import (
    CERTIFY_TOL,
    ERR_BELIEF,
    ERR_NONCONVEX,
    ERR_NONE,
    ERR_TOO_LARGE,
    ERR_UNCERTIFIED,
    I_ALPHA,
    I_EPAR,
    I_G,
    I_INFO,
    I_INFO_APX,
    I_KKT,
    I_LAM_H,
    I_LAM_HE,
    I_LAM_L,
    I_MORC,
    I_PATH_DE,
    I_PATH_DU,
    I_S,
    I_STAGE,
    MAX_ENUM_SIZE,
    PD_TOL,
    STATUS_FAILED,
)
from dualmpc._numba.boxqp import solve_warm, warm_scratch
from dualmpc._numba.condense import apply_f, condense_full, condense_hf, prediction
from dualmpc._numba.linalg import chol, chol_solve, eig_min_max
from dualmpc._numba.specialize import renamed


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
    joseph,
    nonconvex_code,
    clip_fraction,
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
):  # pragma: no cover - compiled
    """Algorithm 1 for the (method, episode) pairs ``lo .. hi-1`` of a flat batch, one after another.

    Disjoint pair ranges can run on different threads (nogil); every per-pair array is indexed
    by the pair, ``scal`` (N_SCAL, pairs, T) by the scalar's column first (each one contiguous).

    method_code: 0 dual, 1 CE, 2 oracle (which shadow input is applied), 3 CE + excitation
    (``clip(u_ce + exc_std[t] excite[e, t])``), 4 Thompson sampling (CE MPC with the model
    ``theta + chol(Sigma) tsamp[e, t]``). ``excite`` (E, T, m) and ``tsamp`` (E, T, p) are only
    read for methods 3 and 4 (pass any 3-d arrays otherwise).
    nonconvex_code: 0 global (face enumeration), 1 raise (err flag), 2 clip alpha.
    ``tag_n, tag_m, tag_N``: empty tuples (sizes read from the arrays and ``N``: one compiled
    version for every size) or tuples of lengths n, m and N, which make the sizes compile-time
    constants. Pass those to :data:`learn_kernel_fixed` (this function under another name, with
    the small helpers inlined): numba compiles it once per size, and its small loops unroll
    (1.6-1.7x faster, the same numbers bit for bit; see dualmpc.study.closed_loop.SPECIALIZE_WORK).
    Writes every output array in place; ``err[pair]`` holds an ERR_* code.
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
    lb = np.empty((1, k))  # the QPs' bounds, as problem 0 of a batch (the box-QP solver indexes problems)
    ub = np.empty((1, k))
    for kk in range(N):
        for c in range(m):
            lb[0, kk * m + c] = umin[c]
            ub[0, kk * m + c] = umax[c]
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
        S = warm_scratch(k)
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
        Hce3 = np.empty((1, k, k))
        Hce = Hce3[0]
        fce2 = np.empty((1, k))
        fce = fce2[0]
        Hw3 = np.empty((1, k, k))
        Hw = Hw3[0]
        fw2 = np.empty((1, k))
        fw = fw2[0]
        Hq3 = np.empty((1, k, k))
        Hq = Hq3[0]
        fq2 = np.empty((1, k))
        fq = fq2[0]
        T13 = np.empty((1, k, k))
        T1 = T13[0]
        Yc = np.empty((n + 1, max(k, n)))
        Wm = np.empty((d, d))
        Lm3 = np.empty((1, d, d))
        Lm = Lm3[0]
        Wd = np.empty(d * d)
        Zp = np.zeros((n, n))
        u_ce2 = np.empty((1, k))
        u_ce = u_ce2[0]
        u_du2 = np.empty((1, k))
        u_du = u_du2[0]
        u_de2 = np.empty((1, k))
        u_de = u_de2[0]
        u_or2 = np.empty((1, k))
        u_or = u_or2[0]
        st_ce = np.zeros((1, k), dtype=np.int8)
        st_du = np.zeros((1, k), dtype=np.int8)
        st_de = np.zeros((1, k), dtype=np.int8)
        st_or = np.zeros((1, k), dtype=np.int8)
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
        H_ts3 = np.empty((1, k, k))
        H_ts = H_ts3[0]
        f_ts2 = np.empty((1, k))
        f_ts = f_ts2[0]
        u_ts2 = np.empty((1, k))
        u_ts = u_ts2[0]
        st_ts = np.zeros((1, k), dtype=np.int8)
        prediction(A_true, B_true, n, m, N, Om_o, Ga_o)
        # the oracle's QP (true model): H once per pair, f = F_or x per step
        H_or3 = np.empty((1, k, k))
        H_or = H_or3[0]
        F_or = np.empty((k, n))
        condense_hf(Om_o, Ga_o, Mst, P, n, m, N, H_or, F_or, T1, np.empty((n, k)), np.empty((n, n)))
        f_or2 = np.empty((1, k))
        f_or = f_or2[0]
        err[pr] = ERR_NONE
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
                _lo, lmax = eig_min_max(T13, 0, k, S[0][1])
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
            nraise = nonconvex_code == 1
            # CE shadow
            st, pa, r1, lv, it, c = solve_warm(
                Hce3, fce2, lb, ub, k, st_ce, u_ce2, S, pd_tol, tol, max_iter, max_enum, False, False
            )
            kmax = r1
            if st == STATUS_FAILED:
                err[pr] = ERR_UNCERTIFIED
            # dual shadow at Sigma
            for i in range(k):
                fq[i] = fce[i] - a_eff * fw[i]
                for j in range(k):
                    Hq[i, j] = Hce[i, j] - a_eff * Hw[i, j]
            st, pa, r2, lv, it, c = solve_warm(
                Hq3, fq2, lb, ub, k, st_du, u_du2, S, pd_tol, tol, max_iter, max_enum, True, nraise
            )
            scal[I_LAM_H, pr, t] = lv
            scal[I_PATH_DU, pr, t] = pa
            kmax = max(kmax, r2)
            if c == ERR_NONCONVEX:
                err[pr] = ERR_NONCONVEX
            elif c == ERR_TOO_LARGE:
                err[pr] = ERR_TOO_LARGE
            elif st == STATUS_FAILED:
                err[pr] = ERR_UNCERTIFIED
            # dual at (1 + eps) Sigma: W scales linearly
            ae = a_eps * (1.0 + eps)
            for i in range(k):
                fq[i] = fce[i] - ae * fw[i]
                for j in range(k):
                    Hq[i, j] = Hce[i, j] - ae * Hw[i, j]
            st, pa, r3, lv, it, c = solve_warm(
                Hq3, fq2, lb, ub, k, st_de, u_de2, S, pd_tol, tol, max_iter, max_enum, True, nraise
            )
            scal[I_LAM_HE, pr, t] = lv
            scal[I_PATH_DE, pr, t] = pa
            kmax = max(kmax, r3)
            if c == ERR_NONCONVEX:
                err[pr] = ERR_NONCONVEX
            elif c == ERR_TOO_LARGE:
                err[pr] = ERR_TOO_LARGE
            elif st == STATUS_FAILED:
                err[pr] = ERR_UNCERTIFIED
            # oracle
            apply_f(F_or, x, k, n, f_or)
            st, pa, r4, lv, it, c = solve_warm(
                H_or3, f_or2, lb, ub, k, st_or, u_or2, S, pd_tol, tol, max_iter, max_enum, False, False
            )
            kmax = max(kmax, r4)
            if st == STATUS_FAILED:
                err[pr] = ERR_UNCERTIFIED
            if meth == 4:
                # a model drawn from the posterior: theta + C xi with Sigma = C C'
                if not chol(Sig, p, Cs, 0.0):
                    err[pr] = ERR_BELIEF
                    break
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
                condense_full(Om_s, Ga_s, x, Mst, P, n, m, N, H_ts, f_ts, True, Ox, T1, Yc)
                st, pa, r5, lv, it, c = solve_warm(
                    H_ts3, f_ts2, lb, ub, k, st_ts, u_ts2, S, pd_tol, tol, max_iter, max_enum, False, False
                )
                kmax = max(kmax, r5)
                if st == STATUS_FAILED:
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
    xs,
    us,
    stage,
    err,
):  # pragma: no cover - compiled
    """Post-learning closed loop: CE MPC with frozen models, (model, episode) pairs ``lo .. hi-1``.

    ``tag_n, tag_m, tag_N`` as in :func:`learn_kernel` (:data:`post_kernel_fixed` for fixed sizes).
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
        S = warm_scratch(k)
        Om = np.empty((N + 1, n, n))
        Ga = np.empty((N + 1, n, k))
        H3 = np.empty((1, k, k))
        H = H3[0]
        F = np.empty((k, n))
        f2 = np.empty((1, k))
        f = f2[0]
        u2 = np.empty((1, k))
        u = u2[0]
        st = np.zeros((1, k), dtype=np.int8)
        x = np.empty(n)
        xn = np.empty(n)
        prediction(A_models[pr], B_models[pr], n, m, N, Om, Ga)
        # the model is frozen: H once per pair, f = F x per step
        condense_hf(Om, Ga, Mst, P, n, m, N, H, F, np.empty((k, k)), np.empty((n, k)), np.empty((n, n)))
        for i in range(n):
            x[i] = xs[pr, 0, i]
        err[pr] = ERR_NONE
        for t in range(T):
            for i in range(n):
                xs[pr, t, i] = x[i]
            apply_f(F, x, k, n, f)
            status, pa, r, lv, it, c = solve_warm(
                H3, f2, lb, ub, k, st, u2, S, PD_TOL, CERTIFY_TOL, max(10, 2 * k), MAX_ENUM_SIZE, False, False
            )
            if status == STATUS_FAILED:
                err[pr] = ERR_UNCERTIFIED if c == ERR_NONE else ERR_TOO_LARGE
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
        for i in range(n):
            xs[pr, T, i] = x[i]


post_kernel_fixed = njit(nogil=True, cache=True)(renamed(post_kernel.py_func, "post_kernel_fixed"))
""":func:`post_kernel` with the small helpers inlined, for size tags that are non-empty tuples."""
