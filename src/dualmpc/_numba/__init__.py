"""Compiled (numba) kernels, one concept per module.

* :mod:`~dualmpc._numba.linalg`: small dense linear algebra (Cholesky, eigenvalue bounds);
* :mod:`~dualmpc._numba.boxqp`: the box-QP solver, batch, single-problem and closed-loop entry points;
* :mod:`~dualmpc._numba.condense`: prediction matrices and the condensed MPC QP;
* :mod:`~dualmpc._numba.closed_loop`: the learning and post-learning closed loops (Algorithm 1);
* :mod:`~dualmpc._numba.specialize`: the size-specialised variants of the closed-loop kernels;
* :mod:`~dualmpc._numba.summary`: the running summary statistics of large studies.

Every code, array slot and tolerance comes from :mod:`dualmpc._codes` (numba freezes module globals as
compile-time constants); the package imports nothing else of :mod:`dualmpc`.
"""
