"""Study configuration: frozen dataclasses whose defaults are the paper's numbers; TOML in and out.

A configuration has four tables::

    [system]   name, Ts, sigma_w2, and A, B for name = "custom"; or a registered benchmark name
               (:data:`dualmpc.model.systems.SYSTEMS`), whose preset (:func:`preset_config`) gives the
               defaults of every key the file leaves out
    [cost]     Q, R, P (empty = Q), N, u_min, u_max
    [prior]    A_offset, B_offset (prior mean = true matrices + offsets), Sigma0_scale
               (Sigma_0 = scale * I), or an explicit theta0 / Sigma0
    [study]    x0, steps, episodes, seed, alpha, eps, methods, belief_form, nonconvex,
               post_learning, excitation_var, excitation_decay, horizon_max_iter, horizon_tol,
               divergence_bound, sensitivity, true_model

and two optional ones: ``[bayes]`` (the DP grid of ``bayes_optimal``) and ``[constraints]`` (state and
input-rate constraints of every MPC of the study, :class:`ConstraintsConfig`; absent: none).

Unknown keys, wrong types and out-of-range values raise :class:`~dualmpc.exceptions.ConfigError`
(or its siblings) naming the key, what was expected and what was found.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from dualmpc import _validate as v
from dualmpc._codes import BNB_NODE_LIMIT, DIVERGENCE_BOUND
from dualmpc._files import read_toml
from dualmpc.exceptions import ConfigError, DualMPCError, InvalidTypeError, OutOfRangeError, UnknownKeywordError
from dualmpc.model.bayes import DPGrid, ScalarGainProblem
from dualmpc.model.belief import vec
from dualmpc.model.systems import SYSTEMS, LinearSystem, double_integrator
from dualmpc.policies.base import MPCCost
from dualmpc.policies.constraints import MPCConstraints, check_constraints
from dualmpc.study.bayes import BayesGridConfig, bayes_problem, check_bayes_study
from dualmpc.study.methods import ALL_METHODS, check_constrained_methods

__all__ = [
    "ALL_METHODS",
    "METHODS",
    "CostConfig",
    "PriorConfig",
    "RunConfig",
    "STUDY_PRESETS",
    "ConstraintsConfig",
    "StudyConfig",
    "SystemConfig",
    "load_config",
    "paper_config",
    "preset_config",
]

METHODS = ("dual", "ce", "oracle")
"""The applied methods of the paper's study (Algorithm 1), the default of ``study.methods``.

:data:`ALL_METHODS` adds the baselines beyond the paper: ``ce_excite`` (CE with excitation
noise), ``thompson`` (Thompson-sampling MPC) and ``dual_horizon`` (dual MPC with the covariance
propagated over the horizon); see :mod:`dualmpc.study.closed_loop`.
"""

Matrix = list[list[float]]


def _listify(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_listify(x) for x in value]
    return value


@dataclass(frozen=True)
class SystemConfig:
    """The true system (eq:true_sys).

    ``name`` is ``"double_integrator"`` (the paper's, with sampling time ``Ts``), ``"custom"``
    (give ``A`` and ``B``) or another name registered in :data:`dualmpc.model.systems.SYSTEMS` (built with
    this ``Ts`` and ``sigma_w2``). ``Ts`` also labels the time axis in seconds.
    """

    name: str = "double_integrator"
    Ts: float = 0.1
    sigma_w2: float = 5e-4
    A: Matrix | None = None
    B: Matrix | None = None

    def build(self) -> LinearSystem:
        """The :class:`LinearSystem` this configuration describes."""
        if self.name == "double_integrator":
            if self.A is not None or self.B is not None:
                raise ConfigError("system.A, system.B: expected none for name = 'double_integrator', found matrices")
            return double_integrator(self.Ts, sigma_w2=self.sigma_w2)
        if self.name == "custom":
            if self.A is None or self.B is None:
                raise ConfigError("system.A, system.B: expected both matrices for name = 'custom', found a missing one")
            return LinearSystem(
                A=np.array(self.A, dtype=float), B=np.array(self.B, dtype=float), sigma_w2=self.sigma_w2, name="custom"
            )
        if self.name in SYSTEMS:
            if self.A is not None or self.B is not None:
                raise ConfigError(f"system.A, system.B: expected none for name = {self.name!r}, found matrices")
            return SYSTEMS[self.name].system(self.Ts, self.sigma_w2)
        raise ConfigError(
            f"system.name: expected 'double_integrator' or 'custom' or a registered system among "
            f"{sorted(SYSTEMS)}, found {self.name!r}"
        )


@dataclass(frozen=True)
class CostConfig:
    """MPC weights, horizon and input box (eq:ce_mpc, eq:dual_mpc); ``P = None`` means ``P = Q``."""

    Q: Matrix = field(default_factory=lambda: [[10.0, 0.0], [0.0, 1.0]])
    R: Matrix = field(default_factory=lambda: [[1.0]])
    P: Matrix | None = None
    N: int = 3
    u_min: list[float] = field(default_factory=lambda: [-10.0])
    u_max: list[float] = field(default_factory=lambda: [10.0])

    def build(self) -> MPCCost:
        """The :class:`MPCCost` this configuration describes."""

        def arr(x: Any) -> np.ndarray:
            return np.asarray(x, dtype=float)

        return MPCCost(
            Q=arr(self.Q),
            R=arr(self.R),
            P=arr(self.Q if self.P is None else self.P),
            N=self.N,
            u_min=arr(self.u_min),
            u_max=arr(self.u_max),
        )


@dataclass(frozen=True)
class PriorConfig:
    """Gaussian prior ``theta_0 ~ N(theta_hat_0, Sigma_0)``.

    By default the paper's biased mean ``[A* + A_offset, B* + B_offset]`` and
    ``Sigma_0 = Sigma0_scale * I``. ``theta0`` (length n(n+m), column-wise vec) and
    ``Sigma0`` (p x p) override them when given.
    """

    A_offset: Matrix | None = field(default_factory=lambda: [[0.5, 0.5], [0.0, 0.25]])
    B_offset: Matrix | None = field(default_factory=lambda: [[0.1], [0.25]])
    Sigma0_scale: float = 1.0
    theta0: list[float] | None = None
    Sigma0: Matrix | None = None

    def build(self, system: LinearSystem) -> tuple[np.ndarray, np.ndarray]:
        """``(theta_hat_0, Sigma_0)`` for the given true system."""
        n, m, p = system.n, system.m, system.p
        if self.theta0 is not None:
            theta0 = v.array("prior.theta0", self.theta0, (p,), batch=False)
        else:
            dA = (
                np.zeros((n, n))
                if self.A_offset is None
                else v.array("prior.A_offset", self.A_offset, (n, n), batch=False)
            )
            dB = (
                np.zeros((n, m))
                if self.B_offset is None
                else v.array("prior.B_offset", self.B_offset, (n, m), batch=False)
            )
            theta0 = vec(np.concatenate([system.A + dA, system.B + dB], axis=1))
        if self.Sigma0 is not None:
            S0 = v.positive_definite("prior.Sigma0", v.array("prior.Sigma0", self.Sigma0, (p, p), batch=False))
        else:
            s = v.scalar("prior.Sigma0_scale", self.Sigma0_scale, low=0.0, low_open=True)
            S0 = s * np.eye(p)
        return theta0, S0


@dataclass(frozen=True)
class RunConfig:
    """Closed-loop and Monte Carlo settings (Algorithm 1; decisions D-NOISE-STREAMS, D-INDEXING, D-ORACLE-BELIEF, D-G-SCALING, D-POST-LEARNING).

    ``excitation_var`` and ``excitation_decay`` set the excitation of ``ce_excite``
    (variance ``excitation_var * (t + 1)^(-excitation_decay)``); ``horizon_max_iter`` and
    ``horizon_tol`` the SQP of ``dual_horizon`` (:mod:`dualmpc.policies.horizon`). They are unused
    unless those methods are in ``methods``. ``divergence_bound`` (decision D-DIVERGENCE): an episode
    whose state has ``max_i |x_t[i]|`` above it, or a non-finite entry, is stopped at that ``t`` and
    flagged (``diverged_step``); ``inf`` stops only non-finite states. ``x0`` must lie within it.
    ``sensitivity`` adds the exact covariance sensitivity ``G_exact`` and Proposition 5.2's flags
    (decision D-G-EXACT) to the full-form results, computed at every logged belief. ``true_model``:
    ``"fixed"`` (the system's ``[A B]`` in every episode, the paper's setting) or ``"prior"`` (each
    episode's true ``[A B]`` drawn from the prior, decision D-TRUE-MODEL: Bayesian studies, where a
    method's mean cost is its Bayes risk).
    """

    x0: list[float] = field(default_factory=lambda: [0.4, 0.1])
    steps: int = 100
    episodes: int = 20
    seed: int = 0
    alpha: float = 1.0
    eps: float = 0.05
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    belief_form: str = "covariance"
    nonconvex: str = "global"
    post_learning: bool = True
    excitation_var: float = 0.25
    excitation_decay: float = 0.0
    horizon_max_iter: int = 50
    horizon_tol: float = 1e-8
    divergence_bound: float = DIVERGENCE_BOUND
    sensitivity: bool = False
    true_model: str = "fixed"
    node_limit: int = BNB_NODE_LIMIT


@dataclass(frozen=True)
class ConstraintsConfig:
    """State and input-rate constraints of every MPC of the study (decision D-CONSTRAINTS), and ``u_init``.

    The keys are the fields of :class:`~dualmpc.policies.constraints.MPCConstraints` (``x_min``, ``x_max``,
    ``C``, ``D``, ``d``, ``C_N``, ``d_N``, ``du_min``, ``du_max``, ``soft``, ``slack_l1``, ``slack_l2``,
    ``fallback``, ``tighten``, ``kappa``), with the same meaning and defaults; a key left out
    constrains nothing. ``u_init`` is the input "applied before step 0", ``u_{-1}`` of the input-rate
    limits at ``t = 0`` (default 0; it must lie inside the input box). With the section in a
    configuration, the CE, dual (at ``Sigma_t`` and ``(1 + eps) Sigma_t``) and oracle shadow solves
    of Algorithm 1, ``ce_excite`` and ``thompson`` all solve the constrained problems, and the results
    hold the safety metrics of the true closed loop (D-SAFETY).
    """

    x_min: list[float] | None = None
    x_max: list[float] | None = None
    C: Matrix | None = None
    D: Matrix | None = None
    d: list[float] | None = None
    C_N: Matrix | None = None
    d_N: list[float] | None = None
    du_min: list[float] | None = None
    du_max: list[float] | None = None
    soft: list[str] = field(default_factory=list)
    slack_l1: float = 1e4
    slack_l2: float = 1e-2
    fallback: str = "soft"
    tighten: str = "none"
    kappa: float = 0.0
    u_init: list[float] | None = None

    def build(self, cost: MPCCost | None = None) -> MPCConstraints:
        """The :class:`~dualmpc.policies.constraints.MPCConstraints`, checked against ``cost`` when given.

        Raises
        ------
        ConfigError, ShapeError, OutOfRangeError, NonFiniteError, InvalidTypeError
            A bad value, the message naming ``constraints.<key>``.
        """
        kwargs = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "u_init"}
        kwargs["soft"] = tuple(self.soft)
        try:
            cons = MPCConstraints(**kwargs)
        except DualMPCError as exc:
            raise type(exc)(f"constraints.{exc}") from None
        if cost is not None:
            check_constraints(cons, cost)
        return cons

    def initial_input(self, cost: MPCCost) -> np.ndarray:
        """``u_init`` as an array of shape (m,) (zeros when not given), checked to lie inside the input box.

        Raises
        ------
        ShapeError, NonFiniteError, OutOfRangeError
            Naming ``constraints.u_init``.
        """
        if self.u_init is None:
            u0 = np.zeros(cost.m)
        else:
            u0 = v.array("constraints.u_init", self.u_init, (cost.m,), batch=False)
        bad = (u0 < cost.u_min) | (u0 > cost.u_max)
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            raise OutOfRangeError(
                f"constraints.u_init: expected the input applied before step 0 inside the input box [cost.u_min, "
                f"cost.u_max], found u_init[{i}] = {u0[i]:g} outside [{cost.u_min[i]:g}, {cost.u_max[i]:g}]"
            )
        return np.asarray(u0, dtype=float)


SECTIONS = {
    "system": SystemConfig,
    "cost": CostConfig,
    "prior": PriorConfig,
    "study": RunConfig,
    "bayes": BayesGridConfig,
    "constraints": ConstraintsConfig,
}
OPTIONAL_SECTIONS = ("constraints",)
"""Sections that are None when a configuration leaves them out (the others take their defaults)."""


@dataclass(frozen=True)
class StudyConfig:
    """The whole study: system, cost, prior and run settings; the defaults reproduce the paper."""

    system: SystemConfig = field(default_factory=SystemConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    study: RunConfig = field(default_factory=RunConfig)
    bayes: BayesGridConfig = field(default_factory=BayesGridConfig)
    constraints: ConstraintsConfig | None = None
    """State and input-rate constraints (``[constraints]``); None: an unconstrained study, the paper's."""

    # ---- construction -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict[str, Any], *, base: StudyConfig | None = None) -> StudyConfig:
        """Build and validate from a nested mapping (as read from TOML); unknown keys raise.

        Keys the mapping leaves out take the paper's defaults; or, when ``[system] name`` is a
        registered benchmark other than the double integrator, that benchmark's preset
        (:func:`preset_config`); or, given ``base``, the values of ``base`` (whose system the
        mapping may then name only if it is the same).
        """
        if not isinstance(data, dict):
            raise InvalidTypeError(f"config: expected a table, found {type(data).__name__}")
        data = _over_preset(data, base)
        unknown = sorted(set(data) - set(SECTIONS))
        if unknown:
            raise UnknownKeywordError(f"config: expected tables among {sorted(SECTIONS)}, found unknown {unknown}")
        parts: dict[str, Any] = {}
        for name, klass in SECTIONS.items():
            if name in OPTIONAL_SECTIONS and name not in data:
                parts[name] = None
                continue
            section = data.get(name, {})
            if not isinstance(section, dict):
                raise InvalidTypeError(f"[{name}]: expected a table, found {type(section).__name__}")
            allowed = {f.name: f for f in fields(klass)}
            bad = sorted(set(section) - set(allowed))
            if bad:
                raise UnknownKeywordError(f"[{name}]: expected keys among {sorted(allowed)}, found unknown {bad}")
            kwargs = {}
            for key, val in section.items():
                kwargs[key] = _coerce(f"{name}.{key}", val, allowed[key].type)
            parts[name] = klass(**kwargs)
        cfg = cls(**parts)
        cfg.validate()
        return cfg

    def replace(self, **changes: Any) -> StudyConfig:
        """A copy with run settings (``[study]`` keys such as ``episodes``, ``alpha``) changed, validated."""
        allowed = {f.name: f for f in fields(RunConfig)}
        bad = sorted(set(changes) - set(allowed))
        if bad:
            raise UnknownKeywordError(f"replace: expected keys among {sorted(allowed)}, found unknown {bad}")
        coerced = {k: _coerce(f"study.{k}", val, allowed[k].type) for k, val in changes.items()}
        cfg = dataclasses.replace(self, study=dataclasses.replace(self.study, **coerced))
        cfg.validate()
        return cfg

    def to_dict(self) -> dict[str, Any]:
        """Nested plain mapping (``None`` entries dropped, as TOML has no null)."""
        out: dict[str, Any] = {}
        for name in SECTIONS:
            if getattr(self, name) is None:  # an optional section left out
                continue
            sec = dataclasses.asdict(getattr(self, name))
            out[name] = {k: _listify(val) for k, val in sec.items() if val is not None}
        return out

    def to_toml(self) -> str:
        """The configuration as commented TOML text (round-trips through :func:`load_config`)."""
        lines: list[str] = []
        for name, table in self.to_dict().items():
            if not table and name not in OPTIONAL_SECTIONS:  # an empty [bayes] table: every key at its default
                continue
            if lines:
                lines.append("")
            lines.append(f"# {_SECTION_DOC[name]}")
            lines.append(f"[{name}]")
            for key, val in table.items():
                lines.append(f"{key} = {toml_value(val)}")
        return "\n".join(lines) + "\n"

    # ---- derived objects -----------------------------------------------------------------
    def bayes_solution_inputs(self) -> tuple[ScalarGainProblem, DPGrid]:
        """The DP problem and grid of the method ``bayes_optimal`` (:mod:`dualmpc.study.bayes`), checked."""
        system, cost = self.system.build(), self.cost.build()
        theta0, Sigma0 = self.prior.build(system)
        check_bayes_study(system, cost, theta0, Sigma0)
        problem = bayes_problem(system, cost, self.study.steps)
        x0 = float(np.asarray(self.study.x0, dtype=float)[0])
        return problem, self.bayes.build(problem, float(theta0[1]), float(Sigma0[1, 1]), x0)

    def validate(self) -> None:
        """Build every derived object once so that bad values fail before any work starts."""
        system = self.system.build()
        cost = self.cost.build()
        if (cost.n, cost.m) != (system.n, system.m):
            raise ConfigError(
                f"cost.Q, cost.R: expected sizes n = {system.n}, m = {system.m} to match the system, "
                f"found n = {cost.n}, m = {cost.m}"
            )
        _theta0, Sigma0 = self.prior.build(system)
        s = self.study
        x0 = v.array("study.x0", s.x0, (system.n,), batch=False)
        bound = v.scalar("study.divergence_bound", s.divergence_bound, low=0.0, low_open=True, finite=False)
        if not np.max(np.abs(x0)) <= bound:
            raise OutOfRangeError(
                f"study.x0: expected a state within study.divergence_bound = {bound:g} (max |x0[i]|; episodes "
                f"beyond it are stopped as diverged), found max |x0[i]| = {np.max(np.abs(x0)):g}"
            )
        v.integer("study.steps", s.steps, low=1)
        v.integer("study.episodes", s.episodes, low=1)
        v.integer("study.seed", s.seed, low=0, high=SEED_MAX)  # TOML and the results file hold 64-bit integers
        v.scalar("study.alpha", s.alpha, low=0.0)
        v.scalar("study.eps", s.eps, low=0.0, low_open=True)
        if not s.methods or any(mth not in ALL_METHODS for mth in s.methods) or len(set(s.methods)) != len(s.methods):
            raise OutOfRangeError(
                f"study.methods: expected distinct names among {list(ALL_METHODS)}, found {s.methods!r}"
            )
        if s.belief_form not in ("covariance", "joseph", "information"):
            raise OutOfRangeError(
                f"study.belief_form: expected 'covariance', 'joseph' or 'information', found {s.belief_form!r}"
            )
        if s.true_model not in ("fixed", "prior"):
            raise OutOfRangeError(f"study.true_model: expected 'fixed' or 'prior', found {s.true_model!r}")
        if s.nonconvex not in ("global", "raise", "clip"):
            raise OutOfRangeError(f"study.nonconvex: expected 'global', 'raise' or 'clip', found {s.nonconvex!r}")
        if "dual_horizon" in s.methods and s.nonconvex == "clip":
            raise OutOfRangeError(
                "study.nonconvex: expected 'global' or 'raise' with method 'dual_horizon' (its SQP solves the "
                "propagated-covariance problem at the requested alpha), found 'clip'"
            )
        v.scalar("study.excitation_var", s.excitation_var, low=0.0)
        v.scalar("study.excitation_decay", s.excitation_decay, low=0.0)
        v.integer("study.horizon_max_iter", s.horizon_max_iter, low=1)
        v.integer("study.node_limit", s.node_limit, low=1)
        v.scalar("study.horizon_tol", s.horizon_tol, low=0.0, low_open=True)
        v.scalar("system.Ts", self.system.Ts, low=0.0, low_open=True)
        if "bayes_optimal" in s.methods and self.constraints is None:
            self.bayes_solution_inputs()
        _check_infinite_bounds(cost, Sigma0, s.alpha, s.nonconvex, system.sigma_w2)
        if self.constraints is not None:
            self.constraints.build(cost)
            self.constraints.initial_input(cost)
            check_constrained_methods(s.methods, sensitivity=s.sensitivity)


def _check_infinite_bounds(cost: MPCCost, Sigma0: np.ndarray, alpha: float, nonconvex: str, sigma_w2: float) -> None:
    """Refuse infinite input bounds where a dual QP of the study may be non-convex.

    The exact non-convex path (face enumeration) needs finite bounds. Every study computes the dual
    QP (for ``S_t``, even when ``dual`` is not an applied method). ``L(Sigma)`` only grows as the
    posterior covariance shrinks, so ``L(Sigma_0)`` positive definite keeps every dual QP convex and
    infinite bounds work; otherwise they are refused here, before any work, instead of failing (or
    giving NaN) in the closed loop.
    """
    infinite = [k for k, b in (("cost.u_min", cost.u_min), ("cost.u_max", cost.u_max)) if not np.all(np.isfinite(b))]
    if not infinite or alpha == 0.0 or nonconvex == "clip":
        return
    from dualmpc.model.information import max_alpha_stage

    amax = float(max_alpha_stage(Sigma0, Q=cost.Q, R=cost.R, sigma_w2=sigma_w2))
    if alpha < amax:
        return
    raise ConfigError(
        f"{', '.join(infinite)}: expected finite input bounds where the dual QP may be non-convex "
        f"(study.alpha = {alpha:g} >= {amax:.6g}, the largest alpha that keeps L(Sigma_0) positive definite; "
        "its exact global solution enumerates the faces of a finite box), found an infinite bound; "
        f'give finite bounds, or study.nonconvex = "clip", or study.alpha < {amax:.6g}'
    )


SEED_MAX = 2**63 - 1
"""The largest ``study.seed``: a TOML integer is 64-bit signed, so ``config.toml`` can give it back."""

_SECTION_DOC = {
    "system": "true system x+ = A x + B u + w, w ~ N(0, sigma_w2 I); name = 'double_integrator', 'custom' (give A, B) "
    "or a registered benchmark (dualmpc.model.systems.SYSTEMS)",
    "cost": "MPC weights Q, R, terminal P (omit for P = Q), horizon N, input box u_min <= u <= u_max",
    "prior": "prior mean = [A* + A_offset, B* + B_offset] (or theta0), Sigma_0 = Sigma0_scale * I (or Sigma0)",
    "bayes": "the DP grid of the method bayes_optimal (dualmpc.model.bayes.DPGrid): x_max, n_x, mu_min, mu_max, "
    "n_mu, s2_min, s2_max, n_s2, n_u, n_quad, u_tol; keys left out follow dualmpc.study.bayes.default_grid",
    "constraints": "state bounds x_min <= x_t <= x_max, stage rows C x + D u <= d, terminal C_N x_N <= d_N, rate "
    "limits du_min <= u_k - u_{k-1} <= du_max (u_init before step 0); soft groups, slack weights, fallback, "
    "tightening (decision D-CONSTRAINTS)",
    "study": "closed loop: x0, steps T, Monte Carlo episodes E, seed, exploration weight alpha, G_t perturbation eps, "
    "applied methods (dual, ce, oracle; beyond the paper ce_excite, thompson, dual_horizon) and their settings; "
    "episodes whose state passes divergence_bound (max |x_t[i]|; inf: non-finite only) are stopped and flagged; "
    "sensitivity = true adds the exact covariance sensitivity G_exact (full form)",
}


def toml_value(val: Any) -> str:
    if isinstance(val, bool):
        return "true" if val else "false"
    if isinstance(val, (int, float)):
        return repr(val)
    if isinstance(val, str):
        return json.dumps(val)
    if isinstance(val, list):
        return "[" + ", ".join(toml_value(x) for x in val) + "]"
    if isinstance(val, dict):  # an inline table (sweep grids)
        return "{ " + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in val.items()) + " }"
    raise InvalidTypeError(f"config value: expected a number, string, bool, list or table, found {val!r}")


_INFINITE_OK = (
    "cost.u_min",
    "cost.u_max",
    "study.divergence_bound",
    "constraints.x_min",
    "constraints.x_max",
    "constraints.du_min",
    "constraints.du_max",
)
"""The config keys whose values may be +-inf (the divergence bound's own check refuses -inf)."""


def _coerce(key: str, value: Any, annotation: Any) -> Any:
    """Type-check one TOML value against a dataclass field annotation (string form)."""
    ann = str(annotation)
    if value is None:
        return None
    if ann.startswith("int"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise InvalidTypeError(f"{key}: expected an integer, found {type(value).__name__} {value!r}")
        return value
    if ann.startswith("float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InvalidTypeError(f"{key}: expected a number, found {type(value).__name__} {value!r}")
        if math.isnan(float(value)) or (math.isinf(float(value)) and key not in _INFINITE_OK):
            raise OutOfRangeError(f"{key}: expected a finite number, found {value!r}")
        return float(value)
    if ann.startswith("bool"):
        if not isinstance(value, bool):
            raise InvalidTypeError(f"{key}: expected true or false, found {type(value).__name__} {value!r}")
        return value
    if ann.startswith("str"):
        if not isinstance(value, str):
            raise InvalidTypeError(f"{key}: expected a string, found {type(value).__name__} {value!r}")
        return value
    if ann.startswith("list[str]"):
        if not isinstance(value, list) or not all(isinstance(x, str) for x in value):
            raise InvalidTypeError(f"{key}: expected a list of strings, found {value!r}")
        return list(value)
    # numeric vectors and matrices
    if isinstance(value, (str, bool)) or not isinstance(value, (list, tuple, np.ndarray)):
        raise InvalidTypeError(f"{key}: expected a list of numbers, found {type(value).__name__} {value!r}")
    try:
        # input bounds may be infinite (unbounded inputs; TOML writes inf and -inf), NaN is refused by MPCCost
        arr = v.array(key, value, (), finite=key not in _INFINITE_OK)
    except DualMPCError:
        raise
    except Exception as exc:
        raise InvalidTypeError(f"{key}: expected a (nested) list of numbers, found {value!r}") from exc
    want_matrix = "list[list" in ann or ann.startswith("Matrix")
    if want_matrix and arr.ndim != 2:
        raise ConfigError(f"{key}: expected a matrix (list of rows), found an array of shape {arr.shape}")
    if not want_matrix and arr.ndim != 1:
        raise ConfigError(f"{key}: expected a list of numbers, found an array of shape {arr.shape}")
    return arr.tolist()


def load_config(path: str | Path, *, base: StudyConfig | None = None) -> StudyConfig:
    """Read and validate a TOML configuration file; keys missing from it take the paper's defaults.

    Or those of a registered benchmark named by its ``[system] name``, or those of ``base``
    (see :meth:`StudyConfig.from_dict`).
    """
    data = read_toml(path, what="config file")
    return StudyConfig.from_dict(data, base=base)


def paper_config() -> StudyConfig:
    """The paper's preset (every default)."""
    return StudyConfig()


def preset_config(name: str) -> StudyConfig:
    """The study preset of a registered benchmark system (:data:`dualmpc.model.systems.SYSTEMS`).

    The benchmark's system, prior (mean offsets and ``Sigma0_scale``), cost (``Q``, ``R``,
    ``P = Q``, ``N``, input box), ``x0`` and ``alpha``; every other setting (steps, episodes,
    seed, eps, ...) is the paper's, and so are ``steps``, ``methods`` and ``true_model`` unless the benchmark
    sets them (``scalar_gain`` does). ``preset_config("double_integrator")`` equals
    :func:`paper_config`. ``name`` may also be a study preset of :data:`STUDY_PRESETS`
    (``paper_constrained``, ``paper_constrained_hard``: the paper's study with state bounds).

    Raises
    ------
    ConfigError
        ``name`` is not registered (the message lists the registered names).
    """
    if isinstance(name, str) and name in STUDY_PRESETS:
        return STUDY_PRESETS[name]()
    if not isinstance(name, str) or name not in SYSTEMS:
        raise ConfigError(
            f"system: expected a registered system name among {sorted(SYSTEMS)}, found {name!r} (or a study "
            f"preset among {sorted(STUDY_PRESETS)})"
        )
    b = SYSTEMS[name]

    def rows(mat: tuple[tuple[float, ...], ...]) -> Matrix:
        return [list(map(float, r)) for r in mat]

    run = dataclasses.replace(RunConfig(), x0=list(b.x0), alpha=b.alpha)
    if b.steps is not None:
        run = dataclasses.replace(run, steps=b.steps)
    if b.methods is not None:
        run = dataclasses.replace(run, methods=list(b.methods))
    if b.true_model is not None:
        run = dataclasses.replace(run, true_model=b.true_model)
    return StudyConfig(
        system=SystemConfig(name=b.name, Ts=b.Ts, sigma_w2=b.sigma_w2),
        cost=CostConfig(Q=rows(b.Q), R=rows(b.R), N=b.N, u_min=list(b.u_min), u_max=list(b.u_max)),
        prior=PriorConfig(
            A_offset=rows(b.A_offset),
            B_offset=rows(b.B_offset),
            Sigma0_scale=b.Sigma0_scale,
            Sigma0=None if b.Sigma0 is None else rows(b.Sigma0),
        ),
        study=run,
    )


PAPER_STATE_BOUNDS = ((-1.0, -1.5), (1.0, 1.5))
"""``(x_min, x_max)`` of the constrained paper presets: ``|x1| <= 1`` (position), ``|x2| <= 1.5`` (velocity)."""


def _paper_constrained() -> StudyConfig:
    lo, hi = PAPER_STATE_BOUNDS
    cons = ConstraintsConfig(x_min=list(lo), x_max=list(hi), soft=["x"])
    return dataclasses.replace(paper_config(), constraints=cons)


def _paper_constrained_hard() -> StudyConfig:
    lo, hi = PAPER_STATE_BOUNDS
    cons = ConstraintsConfig(x_min=list(lo), x_max=list(hi), soft=[], fallback="soft")
    return dataclasses.replace(paper_config(), constraints=cons)


STUDY_PRESETS: dict[str, Callable[[], StudyConfig]] = {
    "paper_constrained": _paper_constrained,
    "paper_constrained_hard": _paper_constrained_hard,
}
"""Study presets beyond the benchmark systems' (``dualmpc paper --system NAME``, :func:`preset_config`).

``paper_constrained``: the paper's study (double integrator, every paper default) with the soft state
bounds ``|x1| <= 1``, ``|x2| <= 1.5`` (:data:`PAPER_STATE_BOUNDS`; the unconstrained dual MPC drives the
position to about 1.3 and the velocity to about 2.1 in its first steps). ``paper_constrained_hard``: the
same bounds hard, with ``fallback = "soft"`` where a hard QP has no feasible point. Their configuration
names the system ``double_integrator`` and holds a ``[constraints]`` section, so its TOML round-trips.
"""


def _over_preset(data: dict[str, Any], base: StudyConfig | None) -> dict[str, Any]:
    """``data`` laid over the tables of ``base``, or of the preset its ``[system] name`` registers.

    Without ``base`` and with no registered name (or the double integrator, whose preset is the
    paper's defaults) ``data`` is returned as is.
    """
    section = data.get("system")
    named = section.get("name") if isinstance(section, dict) else None
    if base is not None:
        if named is not None and named != base.system.name:
            raise ConfigError(
                f"system.name: expected {base.system.name!r} (the preset the configuration is applied to) "
                f"or no name, found {named!r}"
            )
    elif isinstance(named, str) and named in SYSTEMS and named != "double_integrator":
        base = preset_config(named)
    if base is None:
        return data
    merged: dict[str, Any] = base.to_dict()
    for key, table in data.items():
        if isinstance(table, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **table}
        else:
            merged[key] = table  # not a table, or an unknown one: from_dict reports it
    return merged
