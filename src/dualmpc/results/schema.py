"""The results data contract: every variable a results file can hold, with its dims, meaning and paper reference.

This module is the one definition of the contract's names. The dataset builders, the summary form, the
exact-sensitivity add-on and the sweep read it; the tables of ``docs/results.md`` are generated from it
(:func:`markdown_table`; a test holds the page equal to it).

Forms
-----
``full``
    every trace of a study (dims ``method, episode, time[, state | input | param[, param_]]`` and ``model`` for the
    post-learning evaluation);
``summary``
    statistics over episodes per time (a leading ``stat`` dim: mean, std, min, max, q05 .. q95);
``episode``
    one number per (method, episode) for each claim of the report (in both forms);
``sensitivity``
    what :func:`dualmpc.study.sensitivity.add_exact_sensitivity` adds to a full Dataset.

References
----------
A variable's ``refs`` name where it comes from: a LaTeX label of the paper (``eq:St``; its printed number is in
:data:`EQUATION_NUMBERS`), a section, algorithm or proposition of the paper, or the id of a decision of
``docs/decisions.md`` (``D-NONCONVEX``). The results file stores them, joined by ``", "``, as each variable's
``equation`` attribute.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

__all__ = [
    "CONSTRAINED_ONLY",
    "CONSTRAINED_SUMMARY",
    "EPISODE_VARIABLES",
    "EQUATION_NUMBERS",
    "QUANTILES",
    "SCHEMA",
    "SCHEMA_VERSION",
    "SENSITIVITY_VARIABLES",
    "QP_INT_DTYPES",
    "QP_INT_STEPS",
    "STEP_SCALARS",
    "STATS",
    "SUMMARY_VARIABLES",
    "VARIABLES",
    "Variable",
    "markdown_table",
    "variables",
]

STEP_SCALARS = (
    "S",
    "G",
    "E_par",
    "M_orc",
    "stage_cost",
    "info_gain",
    "info_gain_approx",
    "lambda_min_L",
    "lambda_min_H",
    "lambda_min_H_eps",
    "kkt_max",
    "qp_gap_dual",
    "qp_gap_dual_eps",
)
"""The per-step float outputs of the learning closed loop, shape (methods, episodes, T) each (``E_par`` also has a
value at ``t = T``, after the last update, kept apart as ``E_par_final``)."""

QP_INT_STEPS = (
    "qp_path_dual",
    "qp_path_dual_eps",
    "qp_status_dual",
    "qp_status_dual_eps",
    "qp_nodes_dual",
    "qp_nodes_dual_eps",
)
"""The per-step integer records of the dual QPs' solves, shape (methods, episodes, T) each: int8 codes, int32 node
counts (:data:`QP_INT_DTYPES`); -1 where no QP was solved (after an episode stopped, and at ``t = T``)."""
QP_INT_DTYPES = {name: ("int32" if name.startswith("qp_nodes") else "int8") for name in QP_INT_STEPS}
"""The dtype of each of :data:`QP_INT_STEPS`."""

SCHEMA_VERSION = 3
"""Version of the results contract, stored in every results file (``schema_version``)."""

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
"""Quantiles of the summary form."""
STATS = ("mean", "std", "min", "max", "q05", "q25", "q50", "q75", "q95")
"""Coordinates of the summary form's ``stat`` dim."""

EQUATION_NUMBERS: dict[str, int] = {
    "eq:true_sys": 1,
    "eq:regression": 3,
    "eq:ell_reg": 4,
    "eq:S": 5,
    "eq:K": 6,
    "eq:theta_update": 7,
    "eq:Sigma_update": 8,
    "eq:ce_mpc": 10,
    "eq:exact_info_gain": 12,
    "eq:information_update": 13,
    "eq:approx_info_gain": 16,
    "eq:W_definition": 17,
    "eq:W": 18,
    "eq:ldual": 19,
    "eq:L": 20,
    "eq:dual_mpc": 22,
    "eq:shadow_controls": 23,
    "eq:St": 24,
    "eq:Gt": 25,
    "eq:Ecr": 26,
    "eq:Morc": 27,
}
"""The paper's printed equation number of each LaTeX label (``docs/equations.md`` has the whole map)."""

# references that are not equations: text in the file, and the anchor of docs/equations.md they link to
_NAMED_REFS = {
    "Alg. 1": "alg-sep",
    "Sec. IV-E": "sec-oracle",
    "Sec. VI-A (a)": "sec-monte-carlo",
    "Sec. VI-A (b)": "sec-monte-carlo",
    "Prop. 5.2": "prop-lipschitz",
}


@dataclass(frozen=True)
class Variable:
    """One variable of the results contract.

    Attributes
    ----------
    name : str
        Its name in the Dataset.
    dims : tuple of str
        Its dimensions, in order.
    meaning : str
        What it holds (stored as the ``description`` attribute).
    refs : tuple of str
        Paper labels (``eq:St``), paper sections (``Alg. 1``) or decision ids (``D-NONCONVEX``).
    form : str
        ``"full"``, ``"summary"``, ``"episode"`` or ``"sensitivity"``.
    """

    name: str
    dims: tuple[str, ...]
    meaning: str
    refs: tuple[str, ...]
    form: str

    @property
    def equation(self) -> str:
        """The ``equation`` attribute stored in a results file: the references joined by ``", "``."""
        return ", ".join(self.refs)

    def attrs(self) -> dict[str, str]:
        """The variable's attributes in a results file."""
        return {"long_name": self.name, "description": self.meaning, "equation": self.equation}


MET = ("method", "episode", "time")
_POST = ("model", "episode", "time")
_SMT = ("stat", "method", "time")
_SOT = ("stat", "model", "time")


def _v(form: str, name: str, dims: tuple[str, ...], meaning: str, *refs: str) -> Variable:
    return Variable(name, dims, meaning, refs, form)


_FULL = [
    _v("full", "x", (*MET, "state"), "true state x_t of the closed loop", "eq:true_sys"),
    _v("full", "u", (*MET, "input"), "applied input u_t (the method's own first MPC input)", "Alg. 1"),
    _v("full", "w", ("episode", "time", "state"), "process noise w_t, shared by every method of an episode", "eq:true_sys"),
    _v(
        "full", "theta_true", ("episode", "param"),
        "the episode's true vec([A B]), drawn from the prior (only with study.true_model = 'prior')", "D-TRUE-MODEL",
    ),
    _v("full", "u_ce", (*MET, "input"), "CE shadow input pi_CE(x_t, theta_hat_t)", "eq:ce_mpc", "eq:shadow_controls"),
    _v("full", "u_dual", (*MET, "input"), "dual shadow input pi_dual(x_t, theta_hat_t, Sigma_t)", "eq:dual_mpc", "eq:shadow_controls"),
    _v("full", "u_dual_eps", (*MET, "input"), "dual input at the perturbed covariance (1 + eps) Sigma_t", "eq:Gt"),
    _v("full", "u_oracle", (*MET, "input"), "oracle input pi_CE(x_t, theta*)", "Sec. IV-E"),
    _v("full", "theta_hat", (*MET, "param"), "posterior mean theta_hat_t of vec([A B]) before the update with x_{t+1}", "eq:theta_update"),
    _v("full", "Sigma", (*MET, "param", "param_"), "posterior covariance Sigma_t before the update with x_{t+1}", "eq:Sigma_update"),
    _v("full", "S", MET, "separation gap ||u_dual - u_ce||_2", "eq:St"),
    _v("full", "G", MET, "covariance sensitivity ||u_dual_eps - u_dual||_2 / (eps ||Sigma_t||_F)", "eq:Gt"),
    _v("full", "E_par", MET, "model error ||mat(theta_hat_t) - Theta*||_F (also at t = T, after the last update)", "eq:Ecr"),
    _v("full", "M_orc", MET, "oracle mismatch ||u_t - u_oracle||_2", "eq:Morc"),
    _v("full", "stage_cost", MET, "regulation stage cost x_t' Q x_t + u_t' R u_t", "eq:ell_reg"),
    _v("full", "J_reg", MET, "cumulative regulation cost sum_{i<=t} stage_cost_i", "Sec. VI-A (a)"),
    _v("full", "tr_Sigma", MET, "trace of Sigma_t (also at t = T)", "Sec. VI-A (b)"),
    _v("full", "info_gain", MET, "exact one-step information gain log det(Sigma_t) - log det(Sigma_{t+1})", "eq:exact_info_gain"),
    _v("full", "info_gain_approx", MET, "its trace approximation z_t' W(Sigma_t) z_t", "eq:approx_info_gain"),
    _v("full", "lambda_min_L", MET, "smallest eigenvalue of the dual stage matrix L(Sigma_t)", "eq:L"),
    _v("full", "lambda_min_H", MET, "smallest eigenvalue of the condensed Hessian of the dual QP at Sigma_t", "eq:dual_mpc"),
    _v("full", "lambda_min_H_eps", MET, "the same at (1 + eps) Sigma_t", "eq:Gt"),
    _v(
        "full", "qp_path_dual", MET,
        "solver path of the dual shadow QP: 0 convex active set, 1 convex fallback, 2 exact enumeration (non-convex), "
        "3 branch and bound (non-convex, above 12 decision variables), -1 none",
        "D-NONCONVEX",
    ),
    _v("full", "qp_path_dual_eps", MET, "solver path of the perturbed dual QP (codes as qp_path_dual)", "D-NONCONVEX"),
    _v(
        "full", "qp_status_dual", MET,
        "status of the dual shadow QP: 0 optimal (convex), 1 global (non-convex, proved globally optimal), "
        "2 gap (branch and bound at study.node_limit: the best point found), -1 none",
        "D-GLOBAL-BNB",
    ),
    _v("full", "qp_status_dual_eps", MET, "status of the perturbed dual QP (codes as qp_status_dual)", "D-GLOBAL-BNB"),
    _v(
        "full", "qp_gap_dual", MET,
        "relative gap (objective - lower bound) / max(1, |objective|) of the dual shadow QP: 0 where solved exactly "
        "(convex, enumeration), at most 1e-9 where branch and bound proved it",
        "D-GLOBAL-BNB",
    ),
    _v("full", "qp_gap_dual_eps", MET, "the same for the perturbed dual QP", "D-GLOBAL-BNB"),
    _v("full", "qp_nodes_dual", MET, "branch-and-bound nodes of the dual shadow QP (0 on the other paths, -1 none)", "D-GLOBAL-BNB"),
    _v("full", "qp_nodes_dual_eps", MET, "the same for the perturbed dual QP", "D-GLOBAL-BNB"),
    _v("full", "kkt_max", MET, "largest relative KKT residual of the step's QPs (the four shadow QPs, and thompson's own)", "D-CERTIFIED"),
    _v("full", "sqp_iterations", MET, "dual_horizon: SQP iterations of the step (-1 for the other methods)", "D-HORIZON-SQP"),
    _v(
        "full", "sqp_status", MET,
        "dual_horizon: how the step's SQP stopped: 0 converged, 1 max_iter, 2 stalled (-1 for the other methods)",
        "D-HORIZON-SQP",
    ),
    _v(
        "full", "sqp_residual", MET,
        "dual_horizon: first-order residual max abs(U - P_box(U - grad J)) / max(1, max abs(grad J)) of the answer (NaN for the others)",
        "D-HORIZON-SQP",
    ),
    _v(
        "full", "violation", (*MET, "constraint"),
        "amount by which the true closed loop exceeds each state constraint (only with a [constraints] section): "
        "x_t beyond x_max[i] / x_min[i] for t = 1..T, C x_t + D u_t - d for t = 0..T-1, 0 inside, NaN where the "
        "constraint does not apply (state bounds at t = 0, stage rows at t = T)",
        "D-SAFETY",
    ),
    _v(
        "full", "slack_max", MET,
        "largest slack of the applied method's own QP at the step (0 when it met every row; constraints only)",
        "D-CONSTRAINTS", "D-SAFETY",
    ),
    _v(
        "full", "fallback", MET,
        "1 where the applied method's own hard-constrained QP had no feasible point and fell back to all-soft, "
        "0 where not, -1 none (constraints only)",
        "D-CONSTRAINTS", "D-SAFETY",
    ),
    _v("full", "post_x", (*_POST, "state"), "post-learning state: CE MPC (alpha = 0) with the frozen model", "D-POST-LEARNING"),
    _v("full", "post_u", (*_POST, "input"), "post-learning input", "D-POST-LEARNING"),
    _v("full", "post_stage_cost", _POST, "post-learning stage cost", "eq:ell_reg"),
    _v("full", "post_J_reg", _POST, "post-learning cumulative regulation cost", "D-POST-LEARNING"),
    _v("full", "post_E_par", ("model", "episode"), "model error of the frozen model", "eq:Ecr"),
    _v("full", "ep_post_J_final", ("model", "episode"), "post-learning J_reg at the final step t = T-1", "D-POST-LEARNING"),
    _v(
        "full", "post_diverged_step", ("model", "episode"),
        "first time t of the post-learning episode whose state is beyond study.divergence_bound or not finite (its "
        "later entries NaN); -1 if none; -2 if not run (the model's learning episode diverged)",
        "D-DIVERGENCE",
    ),
]  # fmt: skip

_EPISODE = [
    _v("episode", name, ("method", "episode"), meaning, ref)
    for name, meaning, ref in (
        ("ep_J_final", "cumulative regulation cost J_reg at the final step t = T-1", "D-CLAIM-WINDOWS"),
        ("ep_J_2s", "J_reg at t = 2 s (or the last step if earlier)", "D-CLAIM-WINDOWS"),
        ("ep_stage_after_4s", "sum of stage costs from t = 4 s to t = T-1", "D-CLAIM-WINDOWS"),
        ("ep_trSigma_T", "tr Sigma at t = T (after the last update)", "D-CLAIM-WINDOWS"),
        ("ep_E_par_T", "E_par at t = T", "D-CLAIM-WINDOWS"),
        ("ep_M_orc_mean", "time-mean of M_orc over t = 0..T-1", "D-CLAIM-WINDOWS"),
        (
            "ep_S_early_late",
            "mean S over the first max(1, T // 10) steps minus mean S over steps T // 2 .. T-1",
            "D-CLAIM-WINDOWS",
        ),
        ("ep_G_early_late", "the same for G", "D-CLAIM-WINDOWS"),
        (
            "ep_S_rise_4s",
            "mean S over t in [3.5, 4.5) s minus mean S over t in [2, 3) s (NaN if a window is empty)",
            "D-CLAIM-WINDOWS",
        ),
        ("ep_corr_S_trSigma", "Spearman rank correlation of S_t and tr Sigma_t over t = 0..T-1", "D-CLAIM-WINDOWS"),
        ("ep_corr_S_Morc", "Spearman rank correlation of S_t and M_orc_t over t = 0..T-1", "D-CLAIM-WINDOWS"),
        (
            "ep_violation_steps",
            "number of times t at which the true closed loop violates a state constraint (constraints only)",
            "D-SAFETY",
        ),
        ("ep_violation_max", "largest violation over times and constraints, 0 if none (constraints only)", "D-SAFETY"),
        (
            "ep_failure",
            "1 where the episode violates a state constraint (ep_violation_max > 0), else 0 (constraints only)",
            "D-SAFETY",
        ),
        ("ep_fallback_steps", "steps whose applied QP fell back to all-soft (constraints only)", "D-SAFETY"),
        ("ep_slack_mean", "time-mean of slack_max over t = 0..T-1 (constraints only)", "D-SAFETY"),
        ("ep_sqp_iter_mean", "dual_horizon: mean SQP iterations per step (NaN for the other methods)", "D-HORIZON-SQP"),
        (
            "ep_sqp_unconverged",
            "dual_horizon: steps whose SQP stopped before its residual reached tol (NaN for the others)",
            "D-HORIZON-SQP",
        ),
        (
            "ep_sqp_residual_max",
            "dual_horizon: largest first-order residual of the step's SQP answer (NaN for the others)",
            "D-HORIZON-SQP",
        ),
        (
            "diverged_step",
            "first time t whose state is beyond study.divergence_bound or not finite: the episode stopped there "
            "(its later entries NaN, its ep_* statistics NaN), -1 if none",
            "D-DIVERGENCE",
        ),
    )
]

_SUMMARY = [
    _v("summary", "x", (*_SMT, "state"), "state", "eq:true_sys"),
    _v("summary", "u", (*_SMT, "input"), "applied input", "Alg. 1"),
    _v("summary", "S", _SMT, "separation gap", "eq:St"),
    _v("summary", "G", _SMT, "covariance sensitivity", "eq:Gt"),
    _v("summary", "E_par", _SMT, "model error (also at t = T)", "eq:Ecr"),
    _v("summary", "M_orc", _SMT, "oracle mismatch", "eq:Morc"),
    _v("summary", "stage_cost", _SMT, "stage cost", "eq:ell_reg"),
    _v("summary", "J_reg", _SMT, "cumulative regulation cost", "Sec. VI-A (a)"),
    _v("summary", "tr_Sigma", _SMT, "trace of Sigma (also at t = T)", "Sec. VI-A (b)"),
    _v("summary", "info_gain", _SMT, "exact information gain", "eq:exact_info_gain"),
    _v("summary", "info_gain_approx", _SMT, "trace approximation of the information gain", "eq:approx_info_gain"),
    _v("summary", "lambda_min_L", _SMT, "lambda_min of L(Sigma_t)", "eq:L"),
    _v("summary", "lambda_min_H", _SMT, "lambda_min of the dual condensed Hessian", "eq:dual_mpc"),
    _v("summary", "lambda_min_H_eps", _SMT, "the same at (1 + eps) Sigma_t", "eq:Gt"),
    _v("summary", "kkt_max", _SMT, "largest relative KKT residual of the step's QPs", "D-CERTIFIED"),
    _v("summary", "qp_gap_dual", _SMT, "relative gap of the dual shadow QP's solution", "D-GLOBAL-BNB"),
    _v("summary", "qp_gap_dual_eps", _SMT, "the same for the perturbed dual QP", "D-GLOBAL-BNB"),
    _v(
        "summary",
        "unproved_dual",
        _SMT,
        "1 where branch and bound stopped the dual shadow QP at its node limit, unproved (its mean: the share)",
        "D-GLOBAL-BNB",
    ),
    _v(
        "summary",
        "nonconvex_dual",
        _SMT,
        "1 where the dual shadow QP was non-convex (its mean: the share)",
        "D-NONCONVEX",
    ),
    _v(
        "summary",
        "violation_worst",
        _SMT,
        "largest violation over the state constraints at t (0 inside them; NaN where none applies; constraints only)",
        "D-SAFETY",
    ),
    _v(
        "summary",
        "violating",
        _SMT,
        "1 where the true closed loop violates some state constraint at t (its mean: the share; constraints only)",
        "D-SAFETY",
    ),
    _v("summary", "slack_max", _SMT, "largest slack of the applied method's own QP (constraints only)", "D-SAFETY"),
    _v(
        "summary",
        "fallback",
        _SMT,
        "1 where the applied QP fell back to all-soft (its mean: the share; constraints only)",
        "D-SAFETY",
    ),
    _v("summary", "post_x", (*_SOT, "state"), "post-learning state", "D-POST-LEARNING"),
    _v("summary", "post_u", (*_SOT, "input"), "post-learning input", "D-POST-LEARNING"),
    _v("summary", "post_stage_cost", _SOT, "post-learning stage cost", "eq:ell_reg"),
    _v("summary", "post_J_reg", _SOT, "post-learning cumulative cost", "D-POST-LEARNING"),
]

_SENSITIVITY = [
    _v(
        "sensitivity", "G_exact", MET,
        "exact covariance sensitivity ||d u_dual / d eps||_2 / ||Sigma_t||_F at eps = 0 along Sigma -> (1 + eps) "
        "Sigma_t, from the QP's optimality conditions on its active set (post hoc; NaN where undefined)",
        "eq:Gt", "Prop. 5.2",
    ),
    _v(
        "sensitivity", "active_set_change", MET,
        "1 where the dual QP's active set at Sigma_t differs from the one at (1 + eps) Sigma_t (the study's eps); "
        "-1 at t = T",
        "eq:Gt", "Prop. 5.2",
    ),
    _v(
        "sensitivity", "weakly_active", MET,
        "1 where a bound is weakly active (|multiplier| <= tol) or a free input is within tol of a bound: "
        "strict complementarity fails; -1 at t = T",
        "Prop. 5.2",
    ),
    _v(
        "sensitivity", "nonconvex", MET,
        "1 where the dual QP's condensed Hessian is not positive definite (Assumption 5.1 (iii) fails); -1 at t = T",
        "eq:dual_mpc", "D-NONCONVEX",
    ),
    _v(
        "sensitivity", "sensitivity_regular", MET,
        "1 where Proposition 5.2 applies: convex QP, active set unchanged up to (1 + eps) Sigma_t, no weakly active "
        "bound (then G -> G_exact as eps -> 0); -1 at t = T",
        "Prop. 5.2",
    ),
]  # fmt: skip

CONSTRAINED_ONLY = (
    "violation",
    "slack_max",
    "fallback",
    "ep_violation_steps",
    "ep_violation_max",
    "ep_failure",
    "ep_fallback_steps",
    "ep_slack_mean",
)
"""The safety records (D-SAFETY): only in the results of a study with a ``[constraints]`` section (the full form's
records with the ``constraint`` coordinate of :func:`dualmpc.model.safety.constraint_labels`, and the per-episode
statistics of both forms)."""
CONSTRAINED_SUMMARY = ("violation_worst", "violating", "slack_max", "fallback")
"""The summary form's statistics over episodes of a constrained study only (D-SAFETY)."""

SCHEMA: dict[str, dict[str, Variable]] = {
    form: {v.name: v for v in group}
    for form, group in (("full", _FULL), ("episode", _EPISODE), ("summary", _SUMMARY), ("sensitivity", _SENSITIVITY))
}
"""Every variable of the contract, by form and name."""


def variables(*forms: str) -> dict[str, Variable]:
    """The variables of the given forms (later forms do not override earlier ones)."""
    out: dict[str, Variable] = {}
    for form in forms:
        for name, var in SCHEMA[form].items():
            out.setdefault(name, var)
    return out


VARIABLES: dict[str, Variable] = variables("full", "episode")
"""The full form's variables, including the per-episode statistics."""
SUMMARY_VARIABLES: dict[str, Variable] = SCHEMA["summary"]
"""The summary form's per-time statistics (``stat`` = :data:`STATS`)."""
EPISODE_VARIABLES: dict[str, Variable] = SCHEMA["episode"]
"""The per-episode claim statistics (both forms)."""
SENSITIVITY_VARIABLES: dict[str, Variable] = SCHEMA["sensitivity"]
"""What the exact-sensitivity add-on writes."""


def _ref_markdown(ref: str) -> str:
    if ref in EQUATION_NUMBERS:
        anchor = ref.lower().replace(":", "-").replace("_", "-")
        return f"[eq. {EQUATION_NUMBERS[ref]}](equations.md#{anchor}), `{ref}`"
    if ref in _NAMED_REFS:
        return f"[{ref}](equations.md#{_NAMED_REFS[ref]})"
    if ref.startswith("D-"):
        return f"[{ref}](decisions.md#{ref.lower()})"
    raise ValueError(f"schema reference: expected a paper label, section or decision id, found {ref!r}")


def markdown_table(form: str, names: Iterable[str] | None = None) -> str:
    """The Markdown table of one form's variables, as ``docs/results.md`` shows it.

    Parameters
    ----------
    form : str
        ``"full"`` (without the per-episode statistics), ``"summary"``, ``"episode"`` or ``"sensitivity"``.
    names : iterable of str, optional
        Only these variables, in this order (default: all of the form, in schema order).
    """
    group = SCHEMA[form]
    rows = ["| variable | dims | meaning | paper |", "|---|---|---|---|"]
    for name in names if names is not None else group:
        v = group[name]
        meaning = v.meaning.replace("|", "\\|")
        rows.append(f"| `{v.name}` | {', '.join(v.dims)} | {meaning} | {'; '.join(_ref_markdown(r) for r in v.refs)} |")
    return "\n".join(rows)
