"""One highway-env episode driven by a planner, recorded step by step.

The episode ends on a collision or at the time limit. Off-road (the ego centre more than
``off_road_tolerance`` beyond the lane bounds the planner was given, i.e. part of the body
off the paved road) is recorded but does not end it. An ego collision carries its cause and
both cars' states from ``collisions.ego_collision`` (taken where highway-env flags the
contact). Everything in the record except the ``timing`` entry is a deterministic function
of the arguments.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from ..config import PlannerConfig
from ..feasibility import infeasibility_reasons
from ..planners.base import MotionPlanner, StepContext
from .collisions import ego_collision, traffic_crash_counts
from .config import SimConfig
from .control import Command, command_for_interval, road_acceleration
from .env import make_env
from .fallback import brake_is_safer, score_brake, score_plan
from .forensic import StepTrace
from .observe import Observed, Predictor, motion_direction, observe

StepCallback = Callable[[Any, Observed, Any, Command], None]


def _fallback_command(speed: float, a_max: float, steer_max: float, dt: float) -> Command:
    """Brake straight (used when a planner fails; counted in the record)."""
    accel = -min(a_max, speed / dt)
    return Command(acceleration=accel, steering=0.0, clipped=False,
                   action=np.array([accel / a_max, 0.0]))


def _finite(value: float):
    """A time in s for a record: rounded, or None for +inf (never)."""
    return round(float(value), 3) if np.isfinite(value) else None


FOLLOW_WINDOW_S = 1.0  # s: a collision this soon after an infeasible start (or a brake) "follows" it


def _overlaps_at_start(scene, proj) -> bool:
    """A neighbour's centre is inside the ego's collision ellipse at t = 0."""
    obs = np.asarray(scene.obstacles, dtype=np.float64)
    inside = (obs[:, 0] / proj.problem.ellipse_a) ** 2 + (obs[:, 1] / proj.problem.ellipse_b) ** 2 < 1.0
    return bool(np.any(inside & (np.asarray(scene.mask) > 0)))


def run_episode(planner: MotionPlanner, sim: SimConfig, seed: int, *, on_step: StepCallback | None = None,
                render: bool = False, on_reset: Callable[[Any], None] | None = None) -> dict[str, Any]:
    """Drive one episode; returns its record (plain JSON types).

    ``on_step(env, observed, plan, command)`` is called after each plan (for rendering; plan
    is None when the ego brakes instead, command is None for a planner that drives itself).
    ``on_reset(env)`` is called right after the reset (scripted scenes place their cars there).

    At a step whose start is infeasible (``infeasibility_reasons``), the plan is compared
    with braking straight (``fallback.brake_is_safer``: by the selection's rule), and with
    ``sim.brake_when_safer`` the safer one is driven; each such step is listed in
    ``infeasible_steps``.
    """
    config: PlannerConfig = planner.config
    a_max, steer_max = config.projection.problem.a_max, config.vehicle.steer_max
    self_driven = bool(getattr(planner, "drives_itself", False))
    env = make_env(sim, a_max=a_max, steer_max=steer_max, render=render)
    try:
        env.reset(seed=int(seed))
        if on_reset is not None:
            on_reset(env)
        planner.reset(int(seed))
        base = env.unwrapped
        if self_driven:
            planner.take_over(base)
        length = float(base.vehicle.LENGTH)
        speeds, lateral, residuals, plan_ms, choices = [], [], [], [], []
        best_residuals: list[float | None] = []
        feasible_counts: list[int | None] = []
        kinds: list[str | None] = []
        trace = StepTrace(config, sim.dt)
        predictor = Predictor(sim, sim.dt)
        ellipse = (config.projection.problem.ellipse_a, config.projection.problem.ellipse_b)
        infeasible_log: list[dict[str, Any]] = []
        infeasible_at: list[int] = []
        off_road_steps = infeasible_steps = overlap_steps = brake_steps = clipped = failures = 0
        collided, collision_step = False, None
        accel_road = np.zeros(2)
        last_position = np.asarray(base.vehicle.position, dtype=np.float64).copy()
        start_y = float(last_position[1])
        steps = sim.steps
        for k in range(steps):
            observed = observe(base, sim, max_obstacles=config.projection.problem.max_obstacles,
                               ego_acceleration=accel_road, predictor=predictor, ellipse=ellipse)
            displacement = observed.ego_position - last_position
            last_position = observed.ego_position.copy()
            reasons = infeasibility_reasons(observed.scene, config.projection)
            infeasible = bool(reasons)
            overlap = _overlaps_at_start(observed.scene, config.projection)
            infeasible_steps += int(infeasible)
            if infeasible:
                infeasible_at.append(k)
            overlap_steps += int(overlap)
            speed = float(base.vehicle.speed)
            t0 = time.perf_counter()
            plan = command = proposal = None
            if self_driven:
                choice = "self"
                residuals.append(None)
            else:
                try:
                    plan = planner.plan(observed.scene, StepContext(step=k, dt=sim.dt, displacement=displacement))
                    proposal = plan
                    residuals.append(plan.residual)
                    choice = "plan"
                except FloatingPointError:
                    failures += 1
                    residuals.append(None)
                    choice = "failure"
                if infeasible:
                    brake = score_brake(observed.scene, config)
                    entry: dict[str, Any] = {"step": k, "overlap": overlap, "brake_cost": round(brake.meta_cost, 6),
                                             "brake_contact_s": _finite(brake.contact)}
                    if plan is not None:
                        mine = score_plan(plan.xi, observed.scene, config)
                        entry |= {"plan_cost": round(mine.meta_cost, 6), "plan_contact_s": _finite(mine.contact)}
                        if sim.brake_when_safer and brake_is_safer(brake, mine, config):
                            plan, choice = None, "brake"
                    entry["choice"] = choice
                    infeasible_log.append(entry)
                if plan is not None:
                    command = command_for_interval(plan.xi, 0.0, sim.dt, speed=speed,
                                                   heading=float(base.vehicle.heading), length=length,
                                                   a_max=a_max, steer_max=steer_max, basis_config=config.basis)
                else:
                    command = _fallback_command(speed, a_max, steer_max, sim.dt)
                brake_steps += int(choice == "brake")
            choices.append(choice)
            plan_ms.append(1000.0 * (time.perf_counter() - t0))
            proposed = plan if plan is not None else proposal
            info = {} if proposed is None else (proposed.info or {})
            best_residuals.append(None if info.get("best_residual") is None else float(f"{info['best_residual']:.6g}"))
            feasible_counts.append(info.get("feasible"))
            kinds.append(info.get("kind"))
            trace.add(k, observed, proposed, choice, reasons, speed)
            if on_step is not None:
                on_step(env, observed, plan, command)
            if command is not None:
                clipped += int(command.clipped)
                accel_road = road_acceleration(command, speed, motion_direction(base.vehicle), length)
                accel_norm = float(np.hypot(*accel_road))
                if accel_norm > 0.95 * a_max:  # keep the next start state feasible
                    accel_road *= 0.95 * a_max / accel_norm
                action = command.action.astype(np.float32)
            else:  # highway-env drives the ego: report what its controller does
                accel_road = np.asarray(_self_driven_acceleration(base.vehicle), dtype=np.float64)
                action = np.zeros(2, dtype=np.float32)
            _, _, terminated, truncated, _ = env.step(action)
            ego = base.vehicle
            speeds.append(float(ego.speed))
            y = float(ego.position[1])
            lateral.append(y - start_y)
            lower, upper = observed.lane_bounds
            if y < lower - sim.off_road_tolerance or y > upper + sim.off_road_tolerance or not ego.on_road:
                off_road_steps += 1
            if ego.crashed:
                collided, collision_step = True, k
                break
            if terminated or truncated:
                break
        window = int(round(FOLLOW_WINDOW_S / sim.dt))

        def followed(kind: str) -> bool:
            if not collided:
                return False
            recent = range(max(0, collision_step - window), collision_step + 1)
            if kind == "infeasible":
                return any(i in recent for i in infeasible_at)
            return any(choices[i] == "brake" for i in recent)

        collision = ego_collision(base.road) if collided else None
        return {
            "seed": int(seed),
            "steps": len(speeds),
            "planned_steps": steps,
            "sim_time_s": len(speeds) * sim.dt,
            "collided": collided,
            "collision_step": collision_step,
            "collision_cause": None if collision is None else collision["cause"],
            "collision": collision,
            **traffic_crash_counts(base.road),
            "respaced_vehicles": int(getattr(base, "respaced_vehicles", 0)),
            "off_road": off_road_steps > 0,
            "off_road_steps": off_road_steps,
            "infeasible_start_steps": infeasible_steps,
            "overlap_start_steps": overlap_steps,
            "brake_fallback_steps": brake_steps,
            "collision_after_infeasible_start": followed("infeasible"),
            "collision_after_brake": followed("brake"),
            "infeasible_steps": infeasible_log,
            "choice": choices,
            "plan_failures": failures,
            "clipped_commands": clipped,
            "mean_speed": float(np.mean(speeds)) if speeds else 0.0,
            "speed": [round(v, 6) for v in speeds],
            "lateral": [round(v, 6) for v in lateral],
            "residual": [None if r is None else float(f"{r:.6g}") for r in residuals],
            "best_residual": best_residuals,
            "feasible_samples": feasible_counts,
            "sample_kind": kinds,
            "forensic": trace.dump() if collided else None,
            "timing": {"plan_ms": [round(v, 3) for v in plan_ms]},
        }
    finally:
        env.close()


def _self_driven_acceleration(vehicle) -> tuple[float, float]:
    """Road-frame acceleration (m/s^2) of a vehicle highway-env drives, from its last action."""
    action = getattr(vehicle, "action", None) or {}
    along = float(action.get("acceleration", 0.0))
    direction = motion_direction(vehicle)
    return along * float(np.cos(direction)), along * float(np.sin(direction))
