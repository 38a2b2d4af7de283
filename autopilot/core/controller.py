"""The controller core: estimator, target selection, terminal set and MPC in one pure step.

No I/O, no clock of its own (the timer is injected and only measures compute), no logging:
the 10 Hz loop calls :meth:`Controller.step` with the newest state (or :meth:`Controller.coast`
when a period brought none) and sends ``result.u_n``.

Each cycle: the estimator folds in the state, the target is re-solved for the reference,
then the MPC. ``config.disturbance_model`` picks the pair: ``"force"`` (default) estimates
the external force from the belief's nonlinear prediction and targets the exact trim under
it; ``"state"`` (preset ``"paper"``) is the paper's 8-dimensional estimate and linear
target. With ``config.governor_distance_m > 0`` the target is solved for the governed
reference (:func:`~autopilot.core.governor.governed_reference`: at most that far from the
vehicle, on the way to the accepted reference), and the MPC and the target keep both
angle limits less ``config.angle_margin_rad`` and |x|, |y| within the state limit less
``config.position_margin_m``. A reference is accepted or refused on the
accepted reference itself.

The design is scheduled on the trim tilt (``config.tilt_schedule_step_rad``, the force model
only): the MPC's model, terminal set and safe LQR law are linearised about the belief's trims
at every step of tilt within the tilt limit (:class:`ControllerDesign`), and each cycle flies
the cell nearest the tilt of the target it just selected, switching the solver, gamma and
``d_hat`` with it. A tilted vehicle whose thrust holds the height turns tilt into horizontal
force ``1 / cos^2 psi`` times as fast as at hover, so the hover model alone plans braking that
the truth does not need and crosses the tilt limit to keep the box.

The initial reference is ``(0.0, 0.0)`` m until :meth:`Controller.set_reference` accepts
another. When the state limits (or the terminal set) cannot be met from the measured
state, the MPC's relaxed solution is applied and counted as fallback
``Fallback.RELAXED_STATE_LIMITS`` (or ``RELAXED_TERMINAL_SET``); when it gives none, the
fallback is the MPC's status (:class:`~autopilot.core.outcome.MpcStatus`).
Fallbacks, in order, when the MPC gives no verified solution: the next input of the
previous plan (shifted one period per cycle), else the LQR law ``u_ref - K (x - x_ref)``
saturated at the input limit; their published state plans are the linear model's
prediction from the measured state under the input plan. That safe command is computed
before the MPC starts, and the MPC's every solve path shares one budget, the caller's
``time_limit_s`` from the start of :meth:`Controller.step` (the loop passes what is left
of its deadline), by the injected timer. The output is always finite and within the
limits. A :class:`~autopilot.core.fault_injection.FaultPlan` (tests only, none by
default) makes the MPC solve of its cycles fail with status ``MpcStatus.INJECTED_FAULT``.
"""

from __future__ import annotations

import collections
import math
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from autopilot.core.estimator import DisturbanceEstimator, ForceEstimator
from autopilot.core.fault_injection import FaultPlan
from autopilot.core.governor import governed_reference, governor_distance
from autopilot.core.model import N_STATES, ConstraintSet, DiscreteModel, constraint_set, discretise, linearise
from autopilot.core.mpc import MpcMatrices, MpcSolution, MpcSolver, mpc_matrices
from autopilot.core.outcome import Fallback, FallbackKind, MpcStatus, Source
from autopilot.core.replan import NonlinearReplanner
from autopilot.core.targets import Target, TargetSelector, TrimTargetSelector
from autopilot.core.terminal_set import TerminalSet, terminal_set
from autopilot.errors import ControllerError
from autopilot.params import ControllerConfig, VehicleParams

__all__ = ["Controller", "ControllerDesign", "ControllerError", "DesignCell", "Source", "StepResult",
           "TargetDecision", "controller_design", "new_design"]


@dataclass(frozen=True)
class TargetDecision:
    """Answer to a reference request; on refusal the active reference is unchanged."""

    accepted: bool
    reason: str
    reference_m: tuple[float, float]


@dataclass(eq=False)
class StepResult:
    """Everything one cycle decided, with compute times (s) from the injected timer.

    Read-only by convention, not frozen: a frozen dataclass sets each field through
    ``object.__setattr__``, which every cycle would pay for once per field.
    """

    u_n: np.ndarray  # (2,) thrusts to apply, N
    source: Source
    status: MpcStatus
    fallback: FallbackKind | None  # None when the optimal solution of the MPC was applied
    x_plan: np.ndarray  # (N+1, 8)
    u_plan: np.ndarray  # (N, 2), N
    x_ref: np.ndarray
    u_ref: np.ndarray
    d_hat: np.ndarray
    gamma: float
    target_status: str  # "ok", "tilt_capped: <reason>" or "held_previous: <reason>"
    design_tilt_rad: float  # the trim tilt the cycle's model, terminal set and safe law are linearised about
    terminal_active: bool
    iterations: int
    cost: float
    estimator_s: float
    ots_s: float
    mpc_s: float
    total_s: float


@dataclass(frozen=True, eq=False)
class DesignCell:
    """The MPC's set-up about one trim tilt: the discrete model linearised there, its terminal
    set (with the safe law's LQR gain), the MPC's matrices and one solver for them."""

    tilt_rad: float
    model: DiscreteModel
    terminal: TerminalSet
    mpc: MpcMatrices
    solver: MpcSolver
    steady: np.ndarray  # (8, 10): [I - Ad, -Bd], the steady-state residual's matrix


@dataclass(frozen=True, eq=False)
class ControllerDesign:
    """What a :class:`Controller` is built from that depends only on the belief and the
    configuration: the limits and the design cells, one per trim tilt of the schedule
    (``config.tilt_schedule_step_rad``; the hover cell alone when it is 0 or the disturbance
    model is the paper's ``"state"``).

    A cell is made the first time :meth:`cell` asks for it (about 60 ms: the model, the
    DARE, the MPC's matrices and the solver's factorisations), one at a time by
    :meth:`make_next` (as the flight loop does in the idle part of its periods), or all at
    once by :meth:`prepare`. Cells are immutable once made, and neither their solvers nor the
    target selector keep state from one solve to the next, so one design serves any number
    of controllers in one thread (:func:`controller_design` shares it in the process per
    belief and configuration); each controller keeps its own state and a solver of its own
    for checks.
    """

    params: VehicleParams
    config: ControllerConfig
    limits: ConstraintSet
    tilts_rad: tuple[float, ...]  # the schedule's trim tilts, ascending; 0.0 among them
    selector: TargetSelector | TrimTargetSelector  # the target selection the controller flies
    _cells: dict[int, DesignCell] = field(default_factory=dict, repr=False)

    @property
    def hover(self) -> DesignCell:
        """The cell linearised about level hover (the paper's model)."""
        return self.cell(self.tilts_rad.index(0.0))

    def cell_index(self, tilt_rad: float) -> int:
        """The index of the cell whose tilt is nearest ``tilt_rad`` (rad)."""
        tilts = self.tilts_rad
        if len(tilts) == 1 or not math.isfinite(tilt_rad):
            return tilts.index(0.0)
        step = tilts[1] - tilts[0]
        return min(max(round((tilt_rad - tilts[0]) / step), 0), len(tilts) - 1)

    def cell(self, index: int) -> DesignCell:
        """The cell at ``tilts_rad[index]``, made now if it was not yet."""
        made = self._cells.get(index)
        if made is None:
            made = self._cells[index] = _design_cell(self.params, self.config, self.limits, self.tilts_rad[index])
        return made

    def is_made(self, index: int) -> bool:
        """Whether :meth:`cell` returns cell ``index`` without making it."""
        return index in self._cells

    @property
    def unmade(self) -> int:
        """How many cells are not made yet."""
        return len(self.tilts_rad) - len(self._cells)

    def make_next(self) -> bool:
        """Make one cell not yet made, the hover cell first and then outwards from it; False
        (and nothing made) when every cell is."""
        hover = self.tilts_rad.index(0.0)
        for index in sorted(range(len(self.tilts_rad)), key=lambda i: abs(i - hover)):
            if index not in self._cells:
                self.cell(index)
                return True
        return False

    def prepare(self) -> None:
        """Make every cell now, so that no cycle ever waits for one."""
        while self.make_next():
            pass


def _design_cell(params: VehicleParams, config: ControllerConfig, limits: ConstraintSet,
                 tilt_rad: float) -> DesignCell:
    model = discretise(linearise(params, tilt_rad), config.dt_s)
    terminal = terminal_set(model, limits, config)
    matrices = mpc_matrices(model, limits, terminal, config)
    for piece in (model, terminal, matrices):
        for value in vars(piece).values():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False  # shared by every controller built from the design
    steady = np.hstack([np.eye(N_STATES) - model.ad, -model.bd])
    steady.flags.writeable = False
    return DesignCell(tilt_rad, model, terminal, matrices, MpcSolver(model, limits, terminal, config,
                                                                     matrices=matrices), steady)


def schedule_tilts(config: ControllerConfig, limits: ConstraintSet) -> tuple[float, ...]:
    """The trim tilts the design is linearised about: every ``config.tilt_schedule_step_rad``
    both ways, up to the first at or past the MPC's tilt limit (only 0 without a schedule)."""
    step = config.tilt_schedule_step_rad
    if step <= 0.0 or config.disturbance_model != "force":
        return (0.0,)
    count = math.ceil(float(limits.h_limit[limits.names.index("psi")]) / step - 1e-9)
    return tuple(k * step if k else 0.0 for k in range(-count, count + 1))


# The designs of the process, shared: each while anything flies it or while it is the one asked
# for last (so that a controller made after another of the same configuration finds its cells
# made), then freed: a prepared design of the default takes about 200 MB, and an autopilot
# retuned in flight should not keep the designs of its old tunings.
_SHARED: weakref.WeakValueDictionary[tuple[VehicleParams, ControllerConfig], ControllerDesign] = \
    weakref.WeakValueDictionary()
_RECENT: collections.deque[ControllerDesign] = collections.deque(maxlen=1)


def controller_design(model_params: VehicleParams, config: ControllerConfig) -> ControllerDesign:
    """The set-up of a :class:`Controller` for ``model_params`` and ``config``, shared in the
    process (the same object while one is alive: see ``_SHARED`` above); else a
    :func:`new_design`."""
    key = (model_params, config)
    design = _SHARED.get(key)
    if design is None:
        design = _SHARED[key] = new_design(model_params, config)
    _RECENT.append(design)  # in place of the one asked for before
    return design


def new_design(model_params: VehicleParams, config: ControllerConfig) -> ControllerDesign:
    """A design of its own for ``model_params`` and ``config`` (not shared). Only the limits and
    the target selector are made now (about a millisecond); the cells when first needed, or
    by :meth:`ControllerDesign.make_next` and :meth:`~ControllerDesign.prepare`."""
    limits = constraint_set(config, config.angle_margin_rad, config.position_margin_m)
    limits.h.flags.writeable = limits.h_limit.flags.writeable = False
    selector: TargetSelector | TrimTargetSelector
    if config.disturbance_model == "force":
        selector = TrimTargetSelector(model_params, limits)
    else:  # the paper's steady-state equations of the hover model
        selector = TargetSelector(discretise(linearise(model_params), config.dt_s), limits)
    return ControllerDesign(model_params, config, limits, schedule_tilts(config, limits), selector)


class Controller:
    """Offset-free MPC of the paper for one vehicle model and configuration."""

    def __init__(self, model_params: VehicleParams, config: ControllerConfig,
                 timer: Callable[[], float] = time.perf_counter,
                 fault_plan: FaultPlan | None = None, design: ControllerDesign | None = None) -> None:
        """``design`` (from :func:`controller_design` for the same belief and configuration)
        skips the set-up that depends on nothing else; the controller's state starts fresh."""
        if design is None:
            design = controller_design(model_params, config)
        elif design.params != model_params or design.config != config:
            raise ControllerError("the controller design was made for another belief or configuration")
        self._params = model_params
        self._fault_plan = fault_plan
        self._cycle = 0  # step() and coast() calls so far
        self._config = config
        self._timer = timer
        self._design = design
        self._limits = design.limits
        self._cell = design.hover  # the cell in use: model, terminal set, solver
        self._model, self._terminal, self._mpc = self._cell.model, self._cell.terminal, self._cell.solver
        self._selector = design.selector
        self._checker: tuple[DesignCell, MpcSolver] | None = None  # own solver, so checks never disturb step()
        self._estimator = self._new_estimator(None)
        self._replanner = (NonlinearReplanner(model_params, config, self._limits, timer)
                           if config.nonlinear_replan and config.disturbance_model == "force" else None)
        self._u_limit_n = config.input_limit_n
        self._tilt_limit_rad = float(self._limits.h_limit[2])  # the psi row
        self._reference_m = (0.0, 0.0)
        solution = self._selector.solve(self._reference_m, self._estimator.estimate)
        if not solution.admissible or solution.target is None:
            raise ControllerError(f"the initial reference (0, 0) m is not admissible: {solution.reason}")
        self._target = solution.target
        self._d_hat = self._equivalent_disturbance(self._target, self._estimator.estimate)
        self._gamma = self._terminal.gamma_at(self._target.xu_ref)
        self._plan_x: np.ndarray | None = None  # last applied plan, absolute
        self._plan_u: np.ndarray | None = None
        self._plan_index = 0  # periods since that plan was made
        self._replanning = False  # the next cycle re-plans along the last plan (see _solve)
        self._last_input_n: np.ndarray | None = None  # the last command returned: in force until the next acts

    # --- properties -------------------------------------------------------------------
    @property
    def model(self) -> DiscreteModel:
        """Discrete prediction model of the design cell in use (shared, read-only)."""
        return self._model

    @property
    def design(self) -> ControllerDesign:
        """The set-up this controller flies (shared)."""
        return self._design

    @property
    def design_tilt_rad(self) -> float:
        """The trim tilt (rad) the model, terminal set and safe law in use are linearised about."""
        return self._cell.tilt_rad

    @property
    def config(self) -> ControllerConfig:
        """Tuning and limits in use."""
        return self._config

    @property
    def terminal(self) -> TerminalSet:
        """LQR gain, terminal cost and gamma rows of the design cell in use (shared, read-only)."""
        return self._terminal

    @property
    def reference_m(self) -> tuple[float, float]:
        """Active output reference (x, y), m."""
        return self._reference_m

    @property
    def target(self) -> tuple[np.ndarray, np.ndarray]:
        """Active steady state ``x_ref`` and trim input ``u_ref`` (N), copies."""
        return self._target.x_ref.copy(), self._target.u_ref.copy()

    @property
    def d_hat(self) -> np.ndarray:
        """Disturbance of the linear model that the target is solved for, state units per period
        (with ``disturbance_model = "force"``, the one that makes the exact trim a steady state)."""
        return self._d_hat.copy()

    @property
    def disturbance_estimate(self) -> np.ndarray:
        """The estimator's own estimate: the force (2,), N, or ``d_hat`` (8,) for ``"state"``."""
        return self._estimator.estimate

    @property
    def external_force_n(self) -> tuple[float, float]:
        """The estimated external force on the vehicle ``(fx_n, fy_n)``, N; zero with the
        paper's ``"state"`` estimate, which is no force."""
        if isinstance(self._estimator, ForceEstimator):
            return self._estimator.force_n
        return 0.0, 0.0

    @property
    def gamma(self) -> float:
        """Terminal-set size for the active target."""
        return self._gamma

    # --- commands ---------------------------------------------------------------------
    def check_reference(self, y_ref_m: tuple[float, float]) -> TargetDecision:
        """Would :meth:`set_reference` accept ``(x_m, y_m)`` now? Changes nothing.

        The decision uses the current disturbance estimate, as :meth:`set_reference` does;
        its ``reference_m`` is the reference that would then be active.
        """
        ref, solution = self._solve_reference(y_ref_m)
        if isinstance(solution, str):
            return TargetDecision(False, solution, self._reference_m)
        return TargetDecision(True, "", ref)

    def set_reference(self, y_ref_m: tuple[float, float]) -> TargetDecision:
        """Request output reference ``(x_m, y_m)``; refused when no admissible steady state reaches it."""
        ref, solution = self._solve_reference(y_ref_m)
        if isinstance(solution, str):
            return TargetDecision(False, solution, self._reference_m)
        self._reference_m = ref
        self._set_target(solution)
        return TargetDecision(True, "", ref)

    def _solve_reference(self, y_ref_m: tuple[float, float]) -> tuple[tuple[float, float], Target | str]:
        """The reference as floats and its admissible target, or the reason there is none."""
        try:
            ref = (float(y_ref_m[0]), float(y_ref_m[1]))
        except (TypeError, ValueError, IndexError) as exc:
            return self._reference_m, f"reference {y_ref_m!r} is not a pair of numbers: {exc}"
        solution = self._selector.solve(ref, self._estimator.estimate)
        if not solution.admissible or solution.target is None:
            return ref, solution.reason
        return ref, solution.target

    def step(self, state: np.ndarray, time_limit_s: float | None = None, *, delayed: bool = False,
             force_estimate_n: tuple[float, float] | None = None) -> StepResult:
        """One control cycle from the measured ``state`` (8,).

        ``time_limit_s`` is the budget of the whole cycle from this call (s); ``None`` (or
        ``math.inf``) for none, so offline runs do not depend on the machine's load.
        ``delayed``: ``state`` is a prediction over the loop delay; the force estimator then
        takes ``force_estimate_n``, the loop's filter of the measured states (None: none this
        cycle, the estimate holds), instead of comparing predicted states, whose horizon moves
        with the measured delay. The paper's ``"state"`` estimator compares states either way.
        """
        t0 = self._timer()
        cycle = self._cycle
        self._cycle += 1
        x0 = np.asarray(state, dtype=float)
        if x0.shape != (N_STATES,):
            raise ControllerError(f"state has shape {x0.shape}; expected ({N_STATES},)")
        x_list: list[float] = x0.tolist()
        if not all(map(math.isfinite, x_list)):
            self._estimator.invalidate()
            return self._without_state(MpcStatus.NON_FINITE_STATE, t0)

        if delayed and isinstance(self._estimator, ForceEstimator):
            estimate = self._estimator.fold(force_estimate_n)
        else:
            estimate = self._estimator.update(x0)
        t1 = self._timer()
        reference = self._governed_reference(x_list)
        solution = self._selector.solve(reference, estimate)
        if solution.admissible and solution.target is not None:
            self._set_target(solution.target)
            target_status = "ok"
        elif isinstance(self._selector, TrimTargetSelector) and (
                capped := self._selector.tilt_capped(reference, estimate)).admissible and capped.target is not None:
            self._set_target(capped.target)
            target_status = f"tilt_capped: {solution.reason}"
        else:
            target_status = f"held_previous: {solution.reason}"
        self._use_cell(self._design.cell_index(float(self._target.x_ref[2])))
        if solution.target is not None:
            self._d_hat = self._equivalent_disturbance(solution.target, estimate)
        safe = self._safe_command(x0)
        t2 = self._timer()
        budget_s = math.inf if time_limit_s is None else time_limit_s
        if self._fault_plan is not None and cycle in self._fault_plan.cycles:
            mpc = self._injected_fault(x0)
        else:
            mpc = self._solve(x0, None if math.isinf(budget_s) else budget_s, t0)
        t3 = self._timer()

        fallback: FallbackKind | None
        u1_n, u2_n = mpc.u_plan_n[0].tolist()
        if mpc.usable and mpc.source is not None and math.isfinite(u1_n) and math.isfinite(u2_n):
            u_n = self._clipped(u1_n, u2_n)
            self._store_plan(mpc.x_plan, mpc.u_plan_n)
            source, x_plan, u_plan = mpc.source, mpc.x_plan, mpc.u_plan_n
            fallback = None if mpc.relaxed is None else Fallback.relaxed(mpc.relaxed)
        else:
            source, u_n = safe
            shifted = self._shifted_plan() if source is Source.PREVIOUS_PLAN else None
            u_plan = np.tile(u_n, (self._config.horizon, 1)) if shifted is None else shifted[2]
            x_plan = self._mpc.rollout(x0, u_plan, self._target)
            fallback = mpc.status
        if not (math.isfinite(u_n[0]) and math.isfinite(u_n[1])):  # never NaN to an actuator
            u_n = np.full(2, min(self._params.hover_thrust_n, self._u_limit_n))
            source, fallback = Source.LQR_FALLBACK, Fallback.NON_FINITE_COMMAND
            u_plan = np.tile(u_n, (self._config.horizon, 1))
        self._estimator.remember(x0, u_n)
        self._last_input_n = u_n
        # Re-plan next cycle along this plan shifted: it gave something up (a re-made plan that
        # still does, or the MPC's relaxed plan when the budget left the replanner no time).
        self._replanning = self._replanner is not None and (
            (source is Source.QP_NONLINEAR and mpc.relaxed is not None) or source is Source.QP_RELAXED)
        t4 = self._timer()
        return StepResult(
            u_n=u_n, source=source, status=mpc.status, fallback=fallback, x_plan=x_plan,
            u_plan=u_plan, x_ref=self._target.x_ref, u_ref=self._target.u_ref, d_hat=self._d_hat.copy(),
            gamma=self._gamma, target_status=target_status, design_tilt_rad=self._cell.tilt_rad,
            terminal_active=mpc.terminal_active,
            iterations=mpc.iterations, cost=mpc.cost, estimator_s=t1 - t0, ots_s=t2 - t1,
            mpc_s=t3 - t2, total_s=t4 - t0,
        )

    def _solve(self, x0: np.ndarray, time_limit_s: float | None, t0: float) -> MpcSolution:
        """The MPC's solution, or the replanner's (:mod:`autopilot.core.replan`).

        A relaxed plan of the MPC is made again on the nonlinear model, linearised along it.
        After a cycle that flew such a plan and still gave something up (a row or the
        ellipsoid on its own prediction), or flew the MPC's relaxed plan because the budget was
        short, the MPC tries its closed form only, and the plan is made again along the last
        one shifted; the full MPC runs again once a re-made plan gives nothing up, or when the
        replanner does not answer.
        """
        replanner, estimator = self._replanner, self._estimator
        last = self._last_input_n
        if replanner is None or not isinstance(estimator, ForceEstimator):
            return self._mpc.solve(x0, self._target, self._gamma, time_limit_s, start_s=t0, timer=self._timer,
                                   last_input_n=last)
        shifted = self._peek_shifted_plan() if self._replanning else None
        mpc = self._mpc.solve(x0, self._target, self._gamma, time_limit_s, start_s=t0, timer=self._timer,
                              closed_form_only=shifted is not None, last_input_n=last)
        if mpc.status is MpcStatus.DEFERRED and shifted is not None:
            along = shifted[2]
        elif mpc.usable and mpc.source is Source.QP_RELAXED:
            along = mpc.u_plan_n
        else:
            return mpc
        replanned = replanner.solve(x0, along, self._target, self._gamma, estimator.force_n,
                                    self._terminal.p_sqrt_t, time_limit_s, t0, last)
        if replanned is not None:
            return replanned
        if mpc.status is MpcStatus.DEFERRED:  # the MPC's own paths after all
            return self._mpc.solve(x0, self._target, self._gamma, time_limit_s, start_s=t0, timer=self._timer,
                                   last_input_n=last)
        return mpc

    def rehearse(self, state: np.ndarray, time_limit_s: float) -> None:
        """The work of :meth:`step` on ``state`` (finite, (8,)), keeping nothing: target selection
        under the current estimate, the safe command and the MPC within ``time_limit_s``.

        The loop calls it just before a release, so that the cycle finds its code and data in
        the caches. Nothing of the controller changes: the estimate is not updated, the target
        and plan stay, and the MPC's solve is a function of its arguments (it writes scratch
        buffers only). A non-finite state is ignored.
        """
        x0 = np.asarray(state, dtype=float)
        x_list: list[float] = x0.tolist()
        if x0.shape != (N_STATES,) or not all(map(math.isfinite, x_list)):
            return
        start_s = self._timer()
        self._selector.solve(self._governed_reference(x_list), self._estimator.estimate)
        self._safe_command(x0)
        self._mpc.solve(x0, self._target, self._gamma, time_limit_s, start_s=start_s, timer=self._timer,
                        last_input_n=self._last_input_n)

    def _governed_reference(self, x_list: list[float]) -> tuple[float, float]:
        """The reference target selection solves for from the state ``x_list``: the accepted one, governed."""
        distance_m = governor_distance(self._config.governor_distance_m, float(self._target.x_ref[2]),
                                       self._tilt_limit_rad)
        return governed_reference((x_list[0], x_list[1]), self._reference_m, distance_m)

    def forget_last_state(self) -> None:
        """The next state does not follow the last one (the simulator restarted): the
        estimator will not compare them. The reference, d_hat and plan stay."""
        self._estimator.invalidate()

    def coast(self) -> StepResult:
        """A cycle without a state: next input of the previous plan, else the trim input."""
        t0 = self._timer()
        self._cycle += 1
        self._estimator.invalidate()
        return self._without_state(MpcStatus.NO_STATE, t0)

    def is_admissible(self, x0: np.ndarray) -> bool:
        """Whether ``x0`` meets the state limits and an admissible input sequence exists
        from it to the terminal set of the active target (paper II-D)."""
        x = np.asarray(x0, dtype=float)
        if x.shape != (N_STATES,):
            raise ControllerError(f"state has shape {x.shape}; expected ({N_STATES},)")
        if not np.all(np.isfinite(x)):
            return False
        if np.any(np.abs(self._limits.h @ x) > self._limits.h_limit):
            return False
        if self._checker is None or self._checker[0] is not self._cell:
            cell = self._cell
            self._checker = cell, MpcSolver(cell.model, self._limits, cell.terminal, self._config, self._timer,
                                            cell.mpc)
        solution = self._checker[1].solve(x, self._target, self._gamma)
        return solution.usable and solution.relaxed is None

    def reconfiguration_refused(self, config: ControllerConfig) -> str | None:
        """Why :meth:`reconfigure` to ``config`` would fail now, or None. Makes no design cell
        (about a millisecond), so it can answer a parameter change at once."""
        selector = controller_design(self._params, config).selector
        if config.disturbance_model == self._config.disturbance_model:
            estimate = self._estimator.estimate
        else:  # a new estimator starts from zero (a force, or the paper's state disturbance)
            estimate = np.zeros(2 if config.disturbance_model == "force" else N_STATES)
        solution = selector.solve(self._reference_m, estimate)
        if solution.admissible and solution.target is not None:
            return None
        return f"the active reference {self._reference_m} m would not be admissible: {solution.reason}"

    def reconfigure(self, config: ControllerConfig, design: ControllerDesign | None = None) -> Controller:
        """A new controller with ``config`` (and ``design``, as for the constructor), keeping the
        reference, the disturbance estimate and the plan where they fit.

        Raises :class:`ControllerError` when the active reference is not admissible under
        the new limits (:meth:`reconfiguration_refused` says so beforehand).
        """
        new = Controller(self._params, config, self._timer, self._fault_plan, design)
        new._cycle = self._cycle
        if config.disturbance_model == self._config.disturbance_model:
            new._estimator = new._new_estimator(self._estimator.estimate)
        decision = new.set_reference(self._reference_m)
        if not decision.accepted:
            raise ControllerError(f"reference {self._reference_m} m under the new configuration: "
                                  f"{decision.reason}")
        if self._plan_u is not None and config.horizon == self._config.horizon:
            new._plan_x, new._plan_u, new._plan_index = self._plan_x, self._plan_u, self._plan_index
        new._last_input_n = self._last_input_n
        return new

    # --- internals --------------------------------------------------------------------
    def _new_estimator(self, estimate: np.ndarray | None) -> DisturbanceEstimator | ForceEstimator:
        """The estimator ``disturbance_model`` names, starting from ``estimate`` (None: zero)."""
        cfg = self._config
        if cfg.disturbance_model == "force":
            return ForceEstimator(self._params, cfg, estimate)
        return DisturbanceEstimator(self._model, cfg.filter_coefficient, estimate)

    def _injected_fault(self, x0: np.ndarray) -> MpcSolution:
        """A failed solve, as the MPC reports one (plans for inspection only)."""
        horizon = self._config.horizon
        u_plan = np.tile(self._target.u_ref, (horizon, 1))
        return MpcSolution(False, None, MpcStatus.INJECTED_FAULT, None,
                           self._mpc.rollout(x0, u_plan, self._target), u_plan, False, 0,
                           math.nan)

    def _use_cell(self, index: int) -> None:
        """Fly design cell ``index`` from now on (made now if it was not yet); gamma re-sized for it."""
        cell = self._design.cell(index)
        if cell is not self._cell:
            self._cell = cell
            self._model, self._terminal, self._mpc = cell.model, cell.terminal, cell.solver
            self._gamma = self._terminal.gamma_at(self._target.xu_ref)

    def _equivalent_disturbance(self, target: Target, estimate: np.ndarray) -> np.ndarray:
        """The disturbance of the linear model in use that ``target`` was solved for: the paper's
        estimate itself, or (``"force"``) the one that makes the exact trim a steady state,
        ``(I - Ad) x_ref - Bd u_ref - cd``."""
        if isinstance(self._selector, TargetSelector):
            return estimate
        d: np.ndarray = self._cell.steady @ target.xu_ref - self._model.cd
        return d

    def _set_target(self, target: Target) -> None:
        """Make ``target`` the active one; gamma is re-sized only when the steady state changed."""
        if not (target is self._target or target.xu_ref.tolist() == self._target.xu_ref.tolist()):
            self._gamma = self._terminal.gamma_at(target.xu_ref)
        self._target = target

    def _store_plan(self, x_plan: np.ndarray, u_plan: np.ndarray) -> None:
        self._plan_x, self._plan_u, self._plan_index = x_plan, u_plan, 0

    def _shifted_plan(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Next input of the stored plan, and that plan shifted (its tail held), or None;
        the stored plan advances one period."""
        shifted = self._peek_shifted_plan()
        if shifted is not None:
            self._plan_index += 1
        return shifted

    def _peek_shifted_plan(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """What :meth:`_shifted_plan` would return, without advancing the stored plan."""
        if self._plan_u is None or self._plan_x is None or self._plan_index + 1 >= self._plan_u.shape[0]:
            return None
        k = self._plan_index + 1
        horizon = self._plan_u.shape[0]
        idx_u = np.minimum(np.arange(k, k + horizon), horizon - 1)
        idx_x = np.minimum(np.arange(k, k + horizon + 1), horizon)
        u_plan = self._plan_u[idx_u]
        return np.clip(u_plan[0], -self._u_limit_n, self._u_limit_n), self._plan_x[idx_x], u_plan

    def _safe_command(self, x0: np.ndarray) -> tuple[Source, np.ndarray]:
        """The fallback, ready before the MPC starts: source and command (N): the next input of
        the stored plan (not advanced here: the caller does that when it applies it), else the
        saturated LQR law. Its input plan is made only when it is applied."""
        plan_u = self._plan_u
        if plan_u is not None and self._plan_x is not None and self._plan_index + 1 < plan_u.shape[0]:
            u1_n, u2_n = plan_u[self._plan_index + 1].tolist()
            return Source.PREVIOUS_PLAN, self._clipped(u1_n, u2_n)
        e0 = x0 - self._target.x_ref
        with np.errstate(over="ignore", invalid="ignore"):
            u_n = np.clip(self._target.u_ref - self._terminal.k @ e0, -self._u_limit_n,
                          self._u_limit_n)
        if not np.all(np.isfinite(u_n)):  # a state near the float range overflows the law
            u_n = np.clip(self._target.u_ref, -self._u_limit_n, self._u_limit_n)
        return Source.LQR_FALLBACK, u_n

    def _clipped(self, u1_n: float, u2_n: float) -> np.ndarray:
        """The command ``(u1_n, u2_n)`` (N) saturated at the input limit, as ``np.clip`` does (NaN stays)."""
        limit = self._u_limit_n
        return np.array((min(max(u1_n, -limit), limit), min(max(u2_n, -limit), limit)))

    def _without_state(self, status: MpcStatus, t0: float) -> StepResult:
        shifted = self._shifted_plan()
        if shifted is not None:
            u_n, x_plan, u_plan = shifted
            source = Source.COAST_PLAN
        else:
            u_n = np.clip(self._target.u_ref, -self._u_limit_n, self._u_limit_n)
            u_plan = np.tile(u_n, (self._config.horizon, 1))
            x_plan = np.tile(self._target.x_ref, (self._config.horizon + 1, 1))  # steady state
            source = Source.COAST_TRIM
        self._replanning = False
        self._last_input_n = u_n
        total_s = self._timer() - t0
        return StepResult(
            u_n=u_n, source=source, status=status, fallback=status, x_plan=x_plan, u_plan=u_plan,
            x_ref=self._target.x_ref, u_ref=self._target.u_ref, d_hat=self._d_hat.copy(),
            gamma=self._gamma, target_status="ok", design_tilt_rad=self._cell.tilt_rad,
            terminal_active=False, iterations=0,
            cost=math.nan, estimator_s=0.0, ots_s=0.0, mpc_s=0.0, total_s=total_s,
        )

