"""One highway-env episode driven by a planner, recorded step by step.

The episode ends on a collision or at the time limit. Off-road (the ego centre more than
``off_road_tolerance`` beyond the lane bounds the planner was given, i.e. part of the body
off the paved road) is recorded but does not end it. Everything in the record except the
``timing`` entry is a deterministic function of the arguments.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from ..config import PlannerConfig
from ..feasibility import infeasibility_reasons
from ..planners.base import MotionPlanner, StepContext
from .config import SimConfig
from .control import Command, command_for_interval, road_acceleration
from .env import make_env
from .observe import Observed, motion_direction, observe

StepCallback = Callable[[Any, Observed, Any, Command], None]


def _fallback_command(speed: float, a_max: float, steer_max: float, dt: float) -> Command:
    """Brake straight (used when a planner fails; counted in the record)."""
    accel = -min(a_max, speed / dt)
    return Command(acceleration=accel, steering=0.0, clipped=False,
                   action=np.array([accel / a_max, 0.0]))


def _collision_partner(env) -> dict[str, Any] | None:
    """Where the nearest crashed vehicle was relative to the ego (m, road frame) and its speed:
    tells a rear-end hit by traffic (dx < 0) from the ego running into something."""
    ego = env.vehicle
    crashed = [v for v in env.road.vehicles if v is not ego and v.crashed]
    if not crashed:
        return None
    other = min(crashed, key=lambda v: float(np.hypot(*(np.asarray(v.position) - ego.position))))
    dx, dy = (np.asarray(other.position) - np.asarray(ego.position)).tolist()
    return {"dx": round(dx, 4), "dy": round(dy, 4), "speed": round(float(other.speed), 4),
            "ego_speed": round(float(ego.speed), 4)}


def run_episode(planner: MotionPlanner, sim: SimConfig, seed: int, *, on_step: StepCallback | None = None,
                render: bool = False) -> dict[str, Any]:
    """Drive one episode; returns its record (plain JSON types).

    ``on_step(env, observed, plan, command)`` is called after each plan (for rendering).
    """
    config: PlannerConfig = planner.config
    a_max, steer_max = config.projection.a_max, config.vehicle.steer_max
    env = make_env(sim, a_max=a_max, steer_max=steer_max, render=render)
    try:
        env.reset(seed=int(seed))
        planner.reset(int(seed))
        base = env.unwrapped
        length = float(base.vehicle.LENGTH)
        speeds, lateral, residuals, plan_ms = [], [], [], []
        off_road_steps = infeasible_steps = clipped = failures = 0
        collided, collision_step, collision_with = False, None, None
        accel_road = np.zeros(2)
        last_position = np.asarray(base.vehicle.position, dtype=np.float64).copy()
        start_y = float(last_position[1])
        steps = sim.steps
        for k in range(steps):
            observed = observe(base, sim, max_obstacles=config.projection.max_obstacles,
                               ego_acceleration=accel_road)
            displacement = observed.ego_position - last_position
            last_position = observed.ego_position.copy()
            if infeasibility_reasons(observed.scene, config.projection):
                infeasible_steps += 1
            speed = float(base.vehicle.speed)
            t0 = time.perf_counter()
            try:
                plan = planner.plan(observed.scene, StepContext(step=k, dt=sim.dt, displacement=displacement))
                command = command_for_interval(plan.xi, 0.0, sim.dt, speed=speed, heading=float(base.vehicle.heading),
                                               length=length, a_max=a_max, steer_max=steer_max,
                                               basis_config=config.basis)
                residuals.append(plan.residual)
            except FloatingPointError:
                plan = None
                failures += 1
                command = _fallback_command(speed, a_max, steer_max, sim.dt)
                residuals.append(None)
            plan_ms.append(1000.0 * (time.perf_counter() - t0))
            clipped += int(command.clipped)
            if on_step is not None:
                on_step(env, observed, plan, command)
            accel_road = road_acceleration(command, speed, motion_direction(base.vehicle), length)
            accel_norm = float(np.hypot(*accel_road))
            if accel_norm > 0.95 * a_max:  # keep the next start state feasible
                accel_road *= 0.95 * a_max / accel_norm
            _, _, terminated, truncated, _ = env.step(command.action.astype(np.float32))
            ego = base.vehicle
            speeds.append(float(ego.speed))
            y = float(ego.position[1])
            lateral.append(y - start_y)
            lower, upper = observed.lane_bounds
            if y < lower - sim.off_road_tolerance or y > upper + sim.off_road_tolerance or not ego.on_road:
                off_road_steps += 1
            if ego.crashed:
                collided, collision_step = True, k
                collision_with = _collision_partner(base)
                break
            if terminated or truncated:
                break
        traffic_crashes = sum(1 for v in base.road.vehicles if v is not base.vehicle and v.crashed)
        return {
            "seed": int(seed),
            "steps": len(speeds),
            "planned_steps": steps,
            "sim_time_s": len(speeds) * sim.dt,
            "collided": collided,
            "collision_step": collision_step,
            "collision_with": collision_with,
            "traffic_crashes": traffic_crashes,
            "off_road": off_road_steps > 0,
            "off_road_steps": off_road_steps,
            "infeasible_start_steps": infeasible_steps,
            "plan_failures": failures,
            "clipped_commands": clipped,
            "mean_speed": float(np.mean(speeds)) if speeds else 0.0,
            "speed": [round(v, 6) for v in speeds],
            "lateral": [round(v, 6) for v in lateral],
            "residual": [None if r is None else float(f"{r:.6g}") for r in residuals],
            "timing": {"plan_ms": [round(v, 3) for v in plan_ms]},
        }
    finally:
        env.close()
