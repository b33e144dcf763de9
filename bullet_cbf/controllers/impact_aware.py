"""Impact-aware ego controller (paper Sec. III-D, Eq. (7)) with learned target α.

Each tick the ego i chooses its speed s [m/s] along its route tangent t_i:

    min_s  c1 (s − s̄)²  +  c2 Σ_j m_j ḣ_ij(t; s)
    s.t.   ḣ_ik(s) + α_i·H(h_ik) ≥ 0   for every neighbour k in range
           s_min ≤ s ≤ s_max

    m_j = min{ ḣ_ij(t_f) + ᾱ_j·H(h_ij(t_f)), 0 }                       [1/s]

m_j is a *number* computed from a constant-velocity prediction t_f seconds ahead
(paper: x^{t_f} = x^t + (t_f − t) ẋ^t), so the objective is linear in s on top of
the quadratic and each tick is the same 1-D QP as the CBF-QP drivers
(:class:`bullet_cbf.qp.SpeedQp`).  Since ḣ_ij(t; s) = a_ij s + b_ij, the term adds
c2 m_j a_ij to the linear coefficient; with m_j < 0 it rewards a larger ḣ_ij, i.e.
the ego makes room for a target that is predicted to have to react.

Choices the paper leaves open (documented defaults):

* **Targets.**  ``targets=None`` makes every neighbour in range a target, each
  with its own term (the paper's roundabout has 7 agents; a car that will not be
  disturbed contributes m_j = 0, so extra targets cost nothing).  A list of ids
  restricts the terms to those cars (when in range).  Targets include the cars
  behind the ego — those are the ones its merge forces to react.
* **The ego's own constraints cover every neighbour** (the paper's "for every
  neighbour k"), the cars behind it included (``constrain_behind``, default
  True), unlike the CBF-QP drivers' responsibility rule
  (:func:`bullet_cbf.qp.behind`).  Measured on the ramp, 100 seeds of
  ``reproduce efficiency``: with the responsibility rule the ego, once it was
  ahead, ignored the main-lane car closing beside-behind it, and that car's
  CBF-QP, commanding 8 m/s while its speed lagged at 15 m/s under full braking,
  could not keep clear: 1 collision in 100 trials.  With the row kept (a lower
  bound on the ego's speed: it keeps moving away) there were none, at no
  measurable cost in completion time (4.508 ± 0.419 s vs 4.463 ± 0.300 s).
* **ᾱ_j.**  ``obs.learned[j].alpha`` when the learner has accepted estimates
  (``samples > 0``), otherwise ``prior_alpha``: by default the scenario's one prior
  (``[defaults] alpha``, ``obs.prior_alpha``), the α the learner starts from.
* **Whose velocity the target controls.**  h_ij and ḣ_ij are symmetric in (i, j),
  so the target's constraint value ḣ_ji + ᾱ_j H(h_ji) at t_f equals the m_j above
  evaluated with the predicted velocities.  But the target only decides *its own*
  speed s_j along its heading v_j/|v_j|: in the target's rows the ego's predicted
  velocity is a fixed term, and the ego's decision enters the objective only
  through its current ḣ_ij(t; s).  The ego is predicted with its previous chosen
  speed along its tangent (``ego_prediction``: measured by default — on a physical
  car the chosen speed can lie 10 m/s below the actual one while it brakes, and a
  prediction from it saw the ego far behind and m_j = 0), the
  target with its estimated velocity.
* **Acting before the target's QP becomes infeasible.**  At t_f the ego also
  builds the target's whole predicted CBF-QP: its rows against the ego and every
  other car the ego sees (all at their predicted states, with ᾱ_j) over
  s_j ∈ [0, s_max].  That feasible set is an interval, so the check is exact and
  costs microseconds.  If it is empty the target would emergency-brake, which is
  worse than any harsh reaction, so the ego (1) replaces m_j by min(m_j, −d_j),
  where d_j is the ego row's deficit at the target's best remaining speed — the
  amount by which the target's constraint against the ego must rise for its
  problem to become feasible again (the constraint value at the best speed the
  target can still choose), and (2) multiplies it by ``infeasible_gain``.
  Both keep the problem a QP and push in the paper's direction (larger ḣ_ij);
  neither adds a constraint, so the lookahead can never make the ego's own QP
  infeasible (a hard "keep the target feasible" constraint could).  When the
  conflict is between the target and third cars only (d_j = 0) the ego cannot
  resolve it alone; the gain still applies to m_j.  Limitations: the ego only
  knows the cars in *its* sensing range, and a target slower than
  ``min_target_speed`` has no measurable heading, so it is not checked.
* **The ``brake`` form** (:mod:`bullet_cbf.backup`).  The ego's rows above are its
  behaviour; its braking-distance certificates (cars not behind it) are hard, and the QP
  is solved over the behaviour rows inside the certificate's set, or overridden (least
  violation within it) when they do not fit: never infeasible.  In the lookahead a target
  of the ``brake`` form is predicted to need an override instead of being infeasible:
  its behaviour rows do not fit inside its own certificate set at t_f
  (:func:`bullet_cbf.backup_kernels.lookahead`); the rule above is otherwise the same.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, field_validator, model_validator

from bullet_cbf import backup, backup_kernels, cbf_kernels
from bullet_cbf.cbf import (
    BOX_ABOVE,
    BOX_BELOW,
    DEFAULT_Q,
    HOCBF_BETA,
    HOCBF_GAMMA,
    SPEED_LOOP_GAIN,
)
from bullet_cbf.control import Controller, Decision, Params
from bullet_cbf.decisions import active_ids, brake_decision, qp_decision
from bullet_cbf.observation import Observation
from bullet_cbf.qp import (
    BEHIND_COS,
    Solver,
    SpeedQp,
    ahead,
    command_bounds,
    fallback,
    observation_rows,
    padded_alpha,
    violated,
)


class ImpactAwareParams(Params):
    """Parameters of :class:`ImpactAware` (paper Eq. (7))."""

    c1: float = Field(1.0, gt=0.0, description="Weight of (s − s̄)² [-]")
    c2: float = Field(20.0, ge=0.0, description="Weight of m_j·ḣ_ij [m²], so both terms are m²/s²")
    t_f: float = Field(1.0, ge=0.0, description="Lookahead of the prediction [s]")
    targets: tuple[str, ...] | None = Field(
        None, description="Target ids; None = every neighbour in range"
    )
    prior_alpha: tuple[float, ...] | None = Field(
        None,
        description="ᾱ_j when the learner has none [1/s]; None: the scenario's prior, "
        "[defaults] alpha (obs.prior_alpha), where the learner starts too",
    )
    q: int = Field(DEFAULT_Q, ge=1, le=6, description="Terms of the basis H [-]")
    ego_prediction: Literal["previous", "nominal", "measured"] = Field(
        "measured",
        description="Ego speed for the t_f prediction: measured odometry (the paper's "
        "x(t_f) = x + t_f·ẋ), last chosen (nominal at first), or nominal [m/s]",
    )
    infeasible_gain: float = Field(
        2.0, ge=1.0, description="Factor on m_j when the target's QP is predicted infeasible [-]"
    )
    target_max_speed: float | None = Field(
        None, gt=0.0, description="Target's s_max in its predicted QP [m/s]; None = own s_max"
    )
    min_target_speed: float = Field(
        0.5, ge=0.0, description="Below this the target's heading is unknown [m/s]"
    )
    solver: Solver = Field("daqp", description="CasADi conic plugin of the QP (see bullet_cbf.qp)")
    active_tol: float = Field(
        1e-6, gt=0.0, description="Row active when margin ≤ active_tol·(1 + |c_k|) [1/s]"
    )
    target_barrier: Literal["same", "hocbf", "paper", "brake"] = Field(
        "same",
        description="The barrier form the ego assumes for its targets' QPs in the "
        "lookahead's feasibility check: 'same' = the ego's own (obs.barrier)",
    )
    constrain_behind: bool = Field(
        True,
        description="Keep the ego's own CBF rows against the cars behind it too (paper: "
        "'every neighbour'); False applies the drivers' responsibility rule",
    )

    @field_validator("prior_alpha")
    @classmethod
    def _nonnegative(cls, v: tuple[float, ...] | None) -> tuple[float, ...] | None:
        if v is not None and (not v or min(v) < 0.0):
            raise ValueError("must be a non-empty list of values ≥ 0 [1/s]")
        return v

    @model_validator(mode="after")
    def _prior_fits(self) -> ImpactAwareParams:
        if self.prior_alpha is not None and len(self.prior_alpha) > self.q:
            raise ValueError(
                f"prior_alpha has {len(self.prior_alpha)} terms, more than q = {self.q}"
            )
        return self


class ImpactAware(Controller):
    """Impact-aware ego (Eq. (7)); see the module docstring for the choices.

    ``info`` per tick: ``nominal_speed``, ``speed`` [m/s]; ``m`` (dict id → m_j
    [1/s], after the infeasibility rule), ``m_min``; ``predicted_infeasible`` and
    ``predicted_infeasible_targets`` (';'-joined); ``n_constraints``, ``n_active``,
    ``active`` (';'-joined ids binding at the solution); ``infeasible``,
    ``status`` and ``solve_time_us`` [µs] of the QP.
    """

    Params = ImpactAwareParams

    def __init__(self, **params) -> None:
        super().__init__(**params)
        self.qp = SpeedQp(solver=self.params.solver)
        self._previous: float | None = None

    def reset(self, vehicle: str, seed: int) -> None:
        super().reset(vehicle, seed)
        self._previous = None

    def target_alpha(self, obs: Observation, j: str) -> NDArray:
        """ᾱ_j [1/s]: the learned estimate when it has samples, else the prior: this
        controller's ``prior_alpha`` if set, else the scenario's (``obs.prior_alpha``, where
        the learner starts too)."""
        learned = obs.learned.get(j)
        if learned is not None and learned.samples > 0:
            alpha = learned.alpha
        elif self.params.prior_alpha is not None:
            alpha = self.params.prior_alpha
        else:
            alpha = obs.prior_alpha
        return padded_alpha(alpha, self.params.q)

    def _ego_speed_prediction(self, obs: Observation) -> float:
        mode = self.params.ego_prediction
        if mode == "measured":
            return float(obs.me.speed)
        if mode == "previous" and self._previous is not None:
            return self._previous
        return float(obs.nominal_speed)

    def lookahead(
        self, obs: Observation, targets: list[str], alphas: NDArray, v_i: NDArray
    ) -> tuple[NDArray, NDArray, NDArray]:
        """Per target j, at t_f: m_j [1/s], target QP predicted infeasible, ego deficit d_j [1/s].

        ``alphas``: ᾱ_j per target, (len(targets), q) [1/s]; ``v_i``: the ego's
        predicted velocity [m/s].  One numba kernel over the targets
        (:func:`bullet_cbf.cbf_kernels.lookahead`; a Simulation loads it when it is made).
        """

        par, r = self.params, obs.safety_radius
        ids = sorted(obs.others)
        # Nodes at t_f under constant velocity: 0 is the ego, then every neighbour.
        vel = np.array([v_i] + [obs.others[k].velocity for k in ids], dtype=float)
        pos = np.array([obs.me.position] + [obs.others[k].position for k in ids], dtype=float)
        pos = pos + par.t_f * vel
        col = np.array([1 + ids.index(j) for j in targets])

        # m_j = min{ḣ_ij + ᾱ_j·H(h_ij), 0} at t_f (h, ḣ symmetric in i, j); then the
        # target's own predicted CBF-QP in ITS decision s_j along its heading: rows of
        # target j against every node k ≠ j not behind it (row 0: the ego, whose predicted
        # velocity is a fixed term there), s_j in its command bounds.  The other nodes keep
        # their estimated accelerations (the ego's: none, it is predicted at constant
        # speed).  One numba kernel: cbf.row compiled, with
        # cbf.command_box and the feasible intervals.
        acc = np.array([np.zeros(2)] + [obs.others[k].acceleration for k in ids], dtype=float)
        s_max = float(par.target_max_speed or obs.speed_range[1])
        col, alphas = cbf_kernels.c_array(col, np.int64), cbf_kernels.c_array(alphas)
        form = self.target_barrier(obs)
        if form == backup.BRAKE:
            return backup_kernels.lookahead(
                pos, vel, acc, col, alphas, float(r) ** 2, float(r),
                float(par.min_target_speed), s_max, BEHIND_COS, HOCBF_BETA, HOCBF_GAMMA,
                SPEED_LOOP_GAIN, BOX_BELOW, BOX_ABOVE, float(obs.dt), *backup.constants(),
            )  # fmt: skip
        return cbf_kernels.lookahead(
            form != "paper", pos, vel, acc, col, alphas, float(r) ** 2,
            float(par.min_target_speed), s_max, BEHIND_COS, HOCBF_BETA, HOCBF_GAMMA,
            SPEED_LOOP_GAIN, BOX_BELOW, BOX_ABOVE,
        )  # fmt: skip

    def target_barrier(self, obs: Observation) -> str:
        """The barrier form the ego assumes for its targets (``target_barrier``)."""
        form = self.params.target_barrier
        return obs.barrier if form == "same" else form

    def act(self, obs: Observation) -> Decision:
        par = self.params
        lo, hi = command_bounds(obs)
        nominal = float(obs.nominal_speed)
        alpha_i = padded_alpha(obs.alpha, par.q)
        # every neighbour, behind ones included, can be a target: a_ij of each
        every, a_all, c_all = observation_rows(obs, alpha_i, responsible=False)
        # the ego's own constraints: the same rows, or those of the cars not behind it
        if par.constrain_behind or not every:
            ids, a, c = every, a_all, c_all
        else:  # observation_rows(obs, alpha_i): the same rows, those behind dropped
            keep = ahead(obs, [obs.others[k].position for k in every])
            ids, a, c = [k for k, f in zip(every, keep, strict=True) if f], a_all[keep], c_all[keep]
        row = {k: n for n, k in enumerate(every)}
        v_i = self._ego_speed_prediction(obs) * np.asarray(obs.me.tangent, dtype=float)

        # c1 (s − s̄)² + c2 Σ m_j (a_ij s + b_ij) ⇒ h = 2 c1, g = −2 c1 s̄ + c2 Σ m_j a_ij.
        g = -2.0 * par.c1 * nominal
        targets = every if par.targets is None else [j for j in par.targets if j in row]
        flagged: list[str] = []
        m = np.zeros(0)
        if targets:
            alphas = np.array([self.target_alpha(obs, j) for j in targets])
            m, infeasible, deficit = self.lookahead(obs, targets, alphas, v_i)
            m = np.where(infeasible, par.infeasible_gain * np.minimum(m, -deficit), m)
            g += par.c2 * float(m @ a_all[[row[j] for j in targets]])
            flagged = [j for j, bad in zip(targets, infeasible, strict=True) if bad]

        if obs.barrier == backup.BRAKE:
            return self._decide_brake(obs, ids, a, c, g, lo, hi, targets, m, flagged)
        res = self.qp.solve(2.0 * par.c1, g, a, c, lo, hi)
        row = (nominal, len(ids), res.status, res.solve_time_us)
        lookahead = _lookahead_info(targets, m, flagged)
        if not res.feasible:
            speed, brake = fallback(a, c, lo, hi)
            self._previous = speed
            # the rows it cannot meet are what drives the car now (the activity label)
            unmet = active_ids(ids, violated(a, c, speed))
            return qp_decision(speed, False, *row, unmet, brake, **lookahead)
        self._previous = res.x
        return qp_decision(res.x, True, *row, active_ids(ids, res.active(par.active_tol)),
                           **lookahead)  # fmt: skip

    def _decide_brake(self, obs, ids, a, c, g, lbx, ubx, targets, m, flagged) -> Decision:
        """The ``brake`` form's decision (:func:`bullet_cbf.backup.decide`): the QP over the
        behaviour rows inside the certificate's set [lo, U], or the override."""
        par = self.params

        bound, bad = backup_kernels.observation_bound(obs)
        x, override, label, status = backup.decide(
            self.qp, 2.0 * par.c1, g, a, c, lbx, ubx, float(obs.speed_range[0]), bound,
            par.active_tol,
        )  # fmt: skip
        self._previous = x
        return brake_decision(
            float(obs.nominal_speed), len(ids), status, 0.0, x, override, bound, bad,
            active_ids(ids, label), **_lookahead_info(targets, m, flagged),
        )  # fmt: skip


def _lookahead_info(targets: list[str], m: NDArray, flagged: list[str]) -> dict:
    """The lookahead's share of a decision's ``info``: m_j per target [1/s], the least
    m_j, and the targets whose QP it predicts infeasible."""
    return {
        "m": dict(zip(targets, m.tolist(), strict=True)),
        "m_min": float(m.min(initial=0.0)),
        "predicted_infeasible": bool(flagged),
        "predicted_infeasible_targets": ";".join(flagged),
    }
