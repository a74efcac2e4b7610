"""Quadratic programs of the MPC: condensing, and the batched box-constrained solver with certificates."""
