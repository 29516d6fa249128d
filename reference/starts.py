"""Starts for the multi-start Ipopt reference, built from the problem alone.

A start is a trajectory (coefficients xi, 2n) that meets the boundary equalities A xi = b
and follows a simple plan; nothing here looks at any solver's answer. For an anchor xi*
in a scene (ego speed v0, lane bounds [lower, upper], obstacles):

* ``anchor``: xi* itself (Ipopt's cold start);
* ``brake``: the current lateral position (y = 0) while braking at a_max / 2 to a stop;
* for every lane centre c of the road (centres 4 m apart from lower + 1 m to upper - 1 m,
  the layout of highway-env's lanes and of the built-in suite, whose lane bounds are the
  outer lane centres +- 1 m; one centre at the middle on a narrower road):
  - ``lane c cruise``: y moves to c within 4 s (a quintic smoothstep), x at v0;
  - ``lane c anchor``: the same y, with the anchor's own x(t);
  in both, x is kept in the gap of lane c: at least 1.5 a behind the nearest car ahead
  in that lane and 1.5 a ahead of the nearest car behind (cars predicted at constant
  velocity; "in lane c": within half a lane width of c at t = 0);
  - ``lane c anchor free``: the same y with the anchor's x(t) as it is (it passes the
    cars of lane c ahead or behind wherever the anchor does). Lane changes pass on
  either side of the cars in the way and the gaps keep behind or ahead of each car in
  the target lane, so together the starts cover each side of every car in the horizon.

Each plan (x_t, y_t) on the basis' sample times becomes coefficients by least squares with
a small smoothing term, subject to A xi = b (``fit``). Starts closer than 1e-6 (relative
max-norm) to an earlier one are dropped.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from diffproj.config import BasisConfig, BehaviourConfig, ProjectionConfig

from verify.judge import basis as judge_basis
from verify.judge import equality_matrix, equality_rhs, obstacle_centres

LANE_WIDTH = 4.0  # m: highway-env's lanes and the built-in suite's
LANE_EDGE = 1.0  # m: lane bounds sit this far outside the outer lane centres
LANE_CHANGE_S = 4.0  # s: duration of a lane change in the plans
BRAKE_FRACTION = 0.5  # of a_max: the braking plan's deceleration
FOLLOW_GAP = 1.5  # x the ellipse's semi-axis a: distance kept behind a car in the lane
SMOOTHING = 1e-3  # weight of ||Wdd c||^2 in the fit (s^4): keeps the fitted plans smooth


class Start(NamedTuple):
    label: str
    xi: np.ndarray  # (2n,)


def lane_centres(lanes) -> np.ndarray:
    """Lane centres (m, relative to the ego) of a road with lane bounds ``lanes`` [lower, upper]."""
    lower, upper = (float(v) for v in np.asarray(lanes, np.float64).reshape(2))
    first, last = lower + LANE_EDGE, upper - LANE_EDGE
    if last < first:
        return np.array([0.5 * (lower + upper)])
    count = int(np.floor((last - first) / LANE_WIDTH + 1e-9)) + 1
    return first + LANE_WIDTH * np.arange(count)


def fit(x_target, y_target, ego, *, basis_config: BasisConfig = BasisConfig(),
        behaviour_config: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """Coefficients xi (2n,) whose sampled x, y follow the targets (num,) in the least-squares
    sense (plus SMOOTHING ||Wdd c||^2), subject to the boundary equalities of ``ego``."""
    B = judge_basis(basis_config)
    A = equality_matrix(basis_config, behaviour_config)
    b = equality_rhs(ego, behaviour_config)
    n = B.num_coefficients
    H1 = B.W.T @ B.W + SMOOTHING * B.Wdd.T @ B.Wdd
    H = np.zeros((2 * n, 2 * n))
    H[:n, :n], H[n:, n:] = H1, H1
    r = np.concatenate([B.W.T @ np.asarray(x_target, np.float64), B.W.T @ np.asarray(y_target, np.float64)])
    me = A.shape[0]
    K = np.block([[H, A.T], [A, np.zeros((me, me))]])
    return np.linalg.solve(K, np.concatenate([r, b]))[: 2 * n]


def _smoothstep(s):
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def problem_starts(xi_star, scene, config: ProjectionConfig = ProjectionConfig(), *,
                   basis_config: BasisConfig = BasisConfig(),
                   behaviour_config: BehaviourConfig = BehaviourConfig()) -> list[Start]:
    """The starts of the module docstring for the projection of xi* (2n,) in ``scene``."""
    B = judge_basis(basis_config)
    t = B.t
    n = B.num_coefficients
    xi_star = np.asarray(xi_star, np.float64).reshape(-1)
    ego = np.asarray(scene.ego, np.float64).reshape(4)
    v0 = max(float(ego[0]), 0.0)
    fitted = lambda xt, yt: fit(xt, yt, ego, basis_config=basis_config, behaviour_config=behaviour_config)  # noqa: E731
    starts = [Start("anchor", xi_star)]
    d = BRAKE_FRACTION * float(config.problem.a_max)
    t_stop = v0 / d
    brake_x = np.where(t < t_stop, v0 * t - 0.5 * d * t**2, 0.5 * v0 * t_stop)
    starts.append(Start("brake", fitted(brake_x, np.zeros_like(t))))
    anchor_x = B.W @ xi_star[:n]
    cruise_x = v0 * t
    xo, yo = obstacle_centres(scene, t)
    gap = FOLLOW_GAP * float(config.problem.ellipse_a)
    for c in lane_centres(scene.lanes):
        y_plan = float(c) * _smoothstep(t / LANE_CHANGE_S)
        in_lane = np.abs(yo[:, 0] - c) < 0.5 * LANE_WIDTH
        ahead, behind = in_lane & (xo[:, 0] > 0.0), in_lane & (xo[:, 0] <= 0.0)
        lead = np.min(xo[ahead], axis=0) - gap if ahead.any() else np.full_like(t, np.inf)
        trail = np.max(xo[behind], axis=0) + gap if behind.any() else np.full_like(t, -np.inf)

        def in_gap(x_plan):
            return np.where(trail < lead, np.clip(x_plan, trail, lead), np.minimum(x_plan, lead))

        name = f"lane {c:+.1f}"
        starts.append(Start(f"{name} cruise", fitted(in_gap(cruise_x), y_plan)))
        starts.append(Start(f"{name} anchor", fitted(in_gap(anchor_x), y_plan)))
        starts.append(Start(f"{name} anchor free", fitted(anchor_x, y_plan)))
    unique: list[Start] = []
    for s in starts:
        scale = max(1.0, float(np.max(np.abs(s.xi))))
        if all(np.max(np.abs(s.xi - u.xi)) > 1e-6 * scale for u in unique):
            unique.append(s)
    return unique
