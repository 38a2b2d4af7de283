"""Could any controller have kept this flight within its limits? A yardstick for bad flights.

A campaign's verdict says what the controller did. This module says what the vehicle could
have done: it solves, on the *truth* (its parameters, its mean wind, its thruster lag), the
optimal-control problem

    min  a
    s.t. |psi(t)| <= a,  |psi(t) - theta(t)| <= a   at every grid node after the start,
         |x|, |y|, |velocities|, |rates| <= the state limit less a margin,
         |psi_dot| <= a tilt-rate limit less the margin, when one is given,
         |theta| <= a swing limit less the margin, when one is given,
         |u_i| <= the thrust limit (u_i >= a floor, when one is given),  u held per control period,
         the simulator's failsafe law flying for the first ``hold_s`` (no command yet),
         the last node a steady state of the last command (so holding it keeps every limit),

by direct multiple shooting (RK4 nodes, ``substeps`` per period) with IPOPT through CasADi.
``a`` is then the least largest angle with which the flight stays in the box. Every
trajectory found is flown again by the campaign's own simulator (:class:`vehicle_sim.sim.Simulator`
at the flight's integration step, the failsafe during the hold, the commands after it, then
the last command for ``settle_s`` more) and judged by the campaign's own verdict
(:func:`campaign.closed_loop.outcome`). So a *flyable* answer is a proof by example on the
truth, independent of the discretisation. IPOPT is a local method: when it finds nothing,
that is evidence, not a proof, that nothing exists.

The controller knows less than this problem does: it learns the wind from the motion, its
states and commands are late by the link, and gusts and noise come on top. ``hold_s`` prices
that: :func:`tolerated_hold` is the longest reaction time (in control periods of failsafe flight
at the start) after which a flyable trajectory is still found. A flight that is flyable with
a hold of the loop's round trip and more is one a better controller could fly; one that needs
a reaction faster than the estimate can converge is at the edge of what any controller can.

:func:`controller_flight` flies the same flight with the scenario's controller, as ``campaign run``
does, so that the yardstick's answer is reported beside what the controller did.

CasADi is an optional dependency (``pip install -e '.[study]'``): the rest of the campaign
does not need it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from campaign.spec import FlightSpec, SpecError

__all__ = ["HORIZON_S", "MARGIN", "Feasibility", "controller_flight", "least_angle", "replay", "tolerated_hold"]

HORIZON_S = 6.0  # the default horizon: room to come to rest from a start in the envelope
MARGIN = 0.02  # the default tightening of the limits for the grid's error (m, m/s, rad, rad/s)

_ANGLE_PRICE = 1e3  # cost per radian of the largest angle; the smoothing terms below are far cheaper
_SMOOTHING = 1e-4  # per (N per period)^2 of command change and per (rad/s)^2 of rate


@dataclass(frozen=True)
class Feasibility:
    """One optimal-control solve of a flight and its replay on the simulator."""

    hold_s: float  # failsafe flight before the first command
    found: bool  # IPOPT converged
    status: str  # IPOPT's return status
    least_angle_deg: float  # the optimum's largest |psi| or |psi - theta| on the grid (nan if not found)
    replay: dict[str, Any]  # the campaign's outcome row of the replay (max angles, box, verdict, tilt rate, swing)
    tilt_rate_rad_s: float | None = None  # the tilt-rate limit the solve kept, if any
    least_command_n: float = math.nan  # the least thrust the solve commands after the hold (nan if not found)
    swing_limit_rad: float | None = None  # the bound on the load's |theta| the solve kept, if any

    @property
    def rate_kept(self) -> bool:
        """The replay keeps the tilt-rate limit of the solve (true when it had none)."""
        return self.tilt_rate_rad_s is None or self.replay["max_tilt_rate_rad_s"] <= self.tilt_rate_rad_s

    @property
    def swing_kept(self) -> bool:
        """The replay keeps the swing limit of the solve (true when it had none)."""
        return self.swing_limit_rad is None or self.replay["max_swing_rad"] <= self.swing_limit_rad

    @property
    def flyable(self) -> bool:
        """Found, and the replay keeps every limit the campaign judges (angles within its tolerance)
        and the solve's own tilt-rate and swing limits, if it had them."""
        return (self.found and self.rate_kept and self.swing_kept
                and self.replay["verdict"] not in ("lost", "left_box", "limit_violated"))


def _casadi() -> Any:
    try:
        import casadi
    except ImportError as exc:  # an optional dependency: say how to get it
        raise SpecError("the feasibility check needs CasADi: pip install -e '.[study]'") from exc
    return casadi


def _dynamics(ca: Any, spec: FlightSpec, x: Any, thrust: Any) -> Any:
    """The truth's derivative (vehicle_sim.dynamics.derivative) in CasADi symbols, mean wind included."""
    p = spec.truth
    md, ml, lr, arm = p.drone_mass_kg, p.load_mass_kg, p.tether_length_m, p.arm_length_m
    m = md + ml
    psi, th, vx, vy, pd, td = x[2], x[3], x[4], x[5], x[6], x[7]
    ft = thrust[0] + thrust[1]
    sp, cp, st, ct = ca.sin(psi), ca.cos(psi), ca.sin(th), ca.cos(th)
    ax = -(ft * sp * (md + ml * ct * ct) - ft * ml * st * ct * cp - lr * md * ml * st * td**2) / (md * m)
    ay = ft * cp / m + ft * ml * st * ca.sin(psi + th) / (md * m) - p.gravity_m_s2 - lr * ml * ct * td**2 / m
    fx, fy = spec.wind_n
    return ca.vertcat(vx, vy, pd, td, ax + fx / m, ay + fy / m, (thrust[1] - thrust[0]) * arm / p.inertia_kg_m2,
                      ft * ca.sin(psi - th) / (lr * md))


def _failsafe(ca: Any, spec: FlightSpec, x: Any) -> Any:
    """The simulator's failsafe law (vehicle_sim.failsafe.attitude_hold) in CasADi symbols."""
    from vehicle_sim.failsafe import HOLD_DAMPING, HOLD_NATURAL_FREQUENCY_RAD_S

    p, w = spec.truth, HOLD_NATURAL_FREQUENCY_RAD_S
    half_diff = 0.5 * (-w * w * x[2] - 2.0 * HOLD_DAMPING * w * x[6]) * p.inertia_kg_m2 / p.arm_length_m
    limit = p.thrust_limit_n
    return ca.vertcat(ca.fmin(ca.fmax(p.hover_thrust_n - half_diff, -limit), limit),
                      ca.fmin(ca.fmax(p.hover_thrust_n + half_diff, -limit), limit))


def least_angle(spec: FlightSpec, hold_s: float = 0.0, *, horizon_s: float = HORIZON_S, substeps: int = 2,
                margin: float = MARGIN, settle_s: float = 2.0, tilt_rate_rad_s: float | None = None,
                thrust_floor_n: float | None = None, swing_limit_rad: float | None = None) -> Feasibility:
    """The least largest angle with which ``spec``'s start can be kept in the box, after ``hold_s``
    (rounded up to whole control periods) of failsafe flight; see the module docstring. The box,
    speed, rate and swing limits are tightened by ``margin`` (m, m/s, rad/s, rad) for the grid's error, so
    that the replay, which flies the truth at its own step, is judged on the limits themselves.
    ``tilt_rate_rad_s`` bounds ``|psi_dot|`` too, after the hold (the failsafe is the
    simulator's), as a controller that limits its own tilt rate does: the flight's
    ``controller.tilt_rate_limit_rad_s`` asks whether that controller's limits allow it.
    ``thrust_floor_n`` bounds each commanded thrust from below (N, above ``-thrust_limit_n``):
    ``0`` forbids the reverse thrust, with which a trajectory may dive and flip its thrust's
    sign to hold the tilt, out of any trim-linearised controller's reach. ``swing_limit_rad``
    bounds the load's angle from the vertical, ``|theta|``, after the start: how far from
    hanging straight the load must swing for the flight to be kept."""
    ca = _casadi()
    cfg, truth = spec.controller, spec.truth
    period = cfg.dt_s
    if not (math.isfinite(hold_s) and 0.0 <= hold_s < horizon_s):
        raise SpecError(f"hold {hold_s!r} s must lie in [0, horizon {horizon_s} s)")
    if substeps < 1:
        raise SpecError(f"substeps {substeps} must be >= 1")
    if tilt_rate_rad_s is not None and not (math.isfinite(tilt_rate_rad_s) and tilt_rate_rad_s > margin):
        raise SpecError(f"tilt-rate limit {tilt_rate_rad_s!r} rad/s must be finite and above the margin {margin:g}")
    if swing_limit_rad is not None and not (math.isfinite(swing_limit_rad) and margin < swing_limit_rad <= math.pi):
        raise SpecError(f"swing limit {swing_limit_rad!r} rad must lie in ({margin:g}, pi] (above the margin)")
    floor = -truth.thrust_limit_n if thrust_floor_n is None else thrust_floor_n
    if not (math.isfinite(floor) and -truth.thrust_limit_n <= floor < truth.thrust_limit_n):
        raise SpecError(f"thrust floor {thrust_floor_n!r} N must lie in [-{truth.thrust_limit_n:g}, "
                        f"{truth.thrust_limit_n:g}) N, the thrust limit")
    periods = int(round(horizon_s / period))
    held = int(math.ceil(hold_s / period - 1e-9))
    h = period / substeps
    lag = spec.thruster_tau_s
    n_x = 10 if lag > 0.0 else 8  # the thrusts are states when the thrusters lag
    opti = ca.Opti()
    x = opti.variable(n_x, periods * substeps + 1)
    u = opti.variable(2, periods)
    angle = opti.variable()

    def rhs(state: Any, command: Any, failsafe: bool) -> Any:
        acting = _failsafe(ca, spec, state) if failsafe else command
        if lag == 0.0:
            return _dynamics(ca, spec, state, acting)
        return ca.vertcat(_dynamics(ca, spec, state[:8], state[8:]), (acting - state[8:]) / lag)

    def rk4(state: Any, command: Any, failsafe: bool) -> Any:
        k1 = rhs(state, command, failsafe)
        k2 = rhs(state + h / 2 * k1, command, failsafe)
        k3 = rhs(state + h / 2 * k2, command, failsafe)
        k4 = rhs(state + h * k3, command, failsafe)
        return state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    # One RK4 node each, as functions of symbols: the problem calls them (quick to build).
    sym_x, sym_u = ca.SX.sym("x", n_x), ca.SX.sym("u", 2)
    commanded_node = ca.Function("commanded", [sym_x, sym_u], [rk4(sym_x, sym_u, False)])
    failsafe_node = ca.Function("failsafe", [sym_x], [rk4(sym_x, sym_u, True)])
    steady = ca.Function("steady", [sym_x, sym_u], [rhs(sym_x, sym_u, False)])

    start = list(spec.start) + ([truth.hover_thrust_n] * 2 if lag > 0.0 else [])
    opti.subject_to(x[:, 0] == np.array(start))
    for k in range(periods):
        for j in range(substeps):
            i = k * substeps + j
            node = failsafe_node(x[:, i]) if k < held else commanded_node(x[:, i], u[:, k])
            opti.subject_to(x[:, i + 1] == node)
    after = x[:, 1:]
    limit = cfg.state_limit - margin  # the box, the speeds and the rates share the state limit
    opti.subject_to(opti.bounded(-angle, after[2, :], angle))
    opti.subject_to(opti.bounded(-angle, after[2, :] - after[3, :], angle))
    for row in (0, 1, 4, 5, 6, 7):
        opti.subject_to(opti.bounded(-limit, after[row, :], limit))
    if tilt_rate_rad_s is not None:
        rate = min(limit, tilt_rate_rad_s - margin)
        opti.subject_to(opti.bounded(-rate, x[6, held * substeps + 1:], rate))
    if swing_limit_rad is not None:
        opti.subject_to(opti.bounded(-(swing_limit_rad - margin), after[3, :], swing_limit_rad - margin))
    opti.subject_to(opti.bounded(floor, ca.vec(u[:, held:]), truth.thrust_limit_n))
    if held:
        opti.subject_to(ca.vec(u[:, :held]) == truth.hover_thrust_n)  # unused: the failsafe flies
    end = x[:, -1]
    opti.subject_to(steady(end, u[:, -1]) == 0)  # a steady state of the last command
    change = u[:, held + 1:] - u[:, held:-1]
    opti.minimize(_ANGLE_PRICE * angle + _SMOOTHING * (ca.sumsqr(change) + ca.sumsqr(x[6:8, :])))
    opti.set_initial(x, np.tile(np.array(start)[:, None], (1, periods * substeps + 1)))
    opti.set_initial(u, truth.hover_thrust_n)
    opti.set_initial(angle, cfg.psi_limit_rad)
    opti.solver("ipopt", {"expand": True, "print_time": False},
                {"print_level": 0, "sb": "yes", "max_iter": 1000, "tol": 1e-8})
    try:
        solution = opti.solve()
        found = True
    except RuntimeError:  # IPOPT did not converge: the debug values are not a trajectory
        solution = opti.debug
        found = False
    status = str(opti.stats()["return_status"])
    commands = np.asarray(solution.value(u)).reshape(2, periods)
    least = math.degrees(float(solution.value(angle))) if found else math.nan
    least_command = float(commands[:, held:].min()) if found else math.nan  # held < periods: checked above
    return Feasibility(hold_s=held * period, found=found, status=status, least_angle_deg=least,
                       replay=replay(spec, held, commands.T, settle_s), tilt_rate_rad_s=tilt_rate_rad_s,
                       least_command_n=least_command, swing_limit_rad=swing_limit_rad)


def replay(spec: FlightSpec, held_periods: int, commands_n: np.ndarray, settle_s: float) -> dict[str, Any]:
    """Fly ``commands_n`` (periods, 2) on the campaign's simulator after ``held_periods`` of its
    failsafe, hold the last for ``settle_s``; the campaign's outcome row of that truth, with the
    largest ``|psi_dot|`` after the hold (``max_tilt_rate_rad_s``) and the largest ``|theta|``
    (``max_swing_rad``)."""
    from campaign.closed_loop import outcome
    from vehicle_sim.disturbances import Wind
    from vehicle_sim.sim import Simulator

    period = spec.controller.dt_s
    sim = Simulator(spec.truth, spec.start, np.random.default_rng(0), step_s=spec.step_s,
                    thruster_tau_s=spec.thruster_tau_s, wind=Wind(spec.wind_n, 0.0, spec.gust_tau_s), record=True)
    for k, command in enumerate(commands_n):
        if k >= held_periods:
            sim.set_command(command)
        sim.advance(period)
    sim.advance(round(settle_s / spec.step_s) * spec.step_s)
    trace = np.frombuffer(sim.trace).reshape(-1, 8)
    return _with_extremes(outcome(spec, trace, [], 0, ""), trace, int(round(held_periods * period / spec.step_s)) + 1)


def controller_flight(spec: FlightSpec) -> dict[str, Any]:
    """The flight as ``campaign run`` flies it, by the scenario's controller (the yardstick's
    answer beside what the controller did): its row, with the largest ``|psi_dot|``
    (``max_tilt_rate_rad_s``) and ``|theta|`` (``max_swing_rad``) of the truth."""
    from campaign.closed_loop import Flight

    flight = Flight(spec)
    row = flight.run()
    return _with_extremes(row, np.frombuffer(flight.sim.trace).reshape(-1, 8), 0)


def _with_extremes(row: dict[str, Any], trace: np.ndarray, first_step: int) -> dict[str, Any]:
    """``row`` with the largest ``|psi_dot|`` from integration step ``first_step`` on and the largest ``|theta|``."""
    row["max_tilt_rate_rad_s"] = float(np.max(np.abs(trace[first_step:, 6])))
    row["max_swing_rad"] = float(np.max(np.abs(trace[:, 3])))
    return row


def tolerated_hold(spec: FlightSpec, *, from_s: float = 0.0, to_s: float = 1.5,
                   **options: Any) -> tuple[float | None, list[Feasibility]]:
    """The longest failsafe hold, in whole control periods from ``from_s`` up to ``to_s``, after
    which the flight is still flyable (None if not even at ``from_s``), and every solve made on
    the way: the holds step up one period at a time until one is not flyable (``from_s``, rounded
    up to a period, is always tried)."""
    period = spec.controller.dt_s
    first = int(math.ceil(from_s / period - 1e-9))
    last = max(first, int(math.floor(to_s / period + 1e-9)))
    solves: list[Feasibility] = []
    best: float | None = None
    for k in range(first, last + 1):
        result = least_angle(spec, k * period, **options)
        solves.append(result)
        if not result.flyable:
            break
        best = result.hold_s
    return best, solves
