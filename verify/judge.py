"""The projection problem written out from its definitions (NumPy, float64): the judge.

Every verdict of the verification toolkit ("feasible", "converged", each violation figure)
comes from here, for the JAX answers, for plug-in solvers and for the references alike.
Nothing in this module reads diffproj's implementation of the problem (``diffproj.basis``,
``diffproj.qp``, ``diffproj.obstacles``, ``diffproj.constraints``, ``diffproj.projection``):
only the configurations (numbers: degree, horizon, semi-axes, bounds, gains) and the scene
arrays. A wrong basis, obstacle prediction or boundary row in diffproj therefore shows up
as a violation here (``tests/test_verification_quick.py`` breaks each on purpose).

Definitions (paper Table I and eq. 3-4; units m, s):

    basis       B_{k,n}(s) = C(n, k) s^k (1 - s)^(n - k), s = t / T, t on linspace(0, T, num);
                positions x(t) = sum_k c_k B_{k,n}(t / T); velocities and accelerations by
                differentiating each polynomial (power-series coefficients): d/dt = (1/T) d/ds
    obstacles   constant velocity: x_o(t) = x + vx t, y_o(t) = y + vy t (mask == 1 only)
    ellipse     g = 1 - (x - x_o)^2 / a^2 - (y - y_o)^2 / b^2 <= 0         (dimensionless)
    speed       ||(xd, yd)|| - v_max <= 0, and v_min - ||(xd, yd)|| <= 0 if v_min > 0  (m/s)
    accel       ||(xdd, ydd)|| - a_max <= 0                                  (m/s^2)
    lanes       y - upper <= 0, lower - y <= 0                               (m)
    boundary    x(0) = 0, xd(0) = vx, xdd(0) = ax, y(0) = 0, yd(0) = vy, ydd(0) = ay,
                yd(T) = 0 (when terminal_lateral_velocity): A xi = b

``judge`` / ``judge_batch`` turn these into a verdict with the per-dtype tolerances of
``verify.tolerances_reference`` (JUDGE_VIOLATION, JUDGE_EQUALITY).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
from numpy.polynomial import polynomial as P

from diffproj.config import BasisConfig, BehaviourConfig, ProjectionConfig

from verify import tolerances_reference as TOL

GROUPS = ("obstacle", "speed_max", "speed_min", "acceleration", "lane_upper", "lane_lower")
# Below this norm (m/s or m/s^2) a velocity/acceleration has no direction; the Jacobian of
# its norm then uses the +x direction.
_TINY_NORM = 1e-6


# ------------------------------------------------------------------------------ basis
def bernstein_from_formula(degree: int, horizon: float, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(W, Wd, Wdd), each (len(t), degree + 1): B_{k,n}(t / T) and its first and second
    time derivatives (1/s, 1/s^2), from the power-series expansion of each polynomial."""
    s = np.asarray(t, np.float64) / horizon
    cols: tuple[list, list, list] = ([], [], [])
    for k in range(degree + 1):
        # C(n, k) s^k (1 - s)^(n - k) as power-series coefficients in s
        poly = P.polymul(np.eye(1, k + 1, k)[0], P.polypow([1.0, -1.0], degree - k)) * math.comb(degree, k)
        cols[0].append(P.polyval(s, poly))
        cols[1].append(P.polyval(s, P.polyder(poly, 1)) / horizon)
        cols[2].append(P.polyval(s, P.polyder(poly, 2)) / horizon**2)
    return tuple(np.stack(c, axis=1) for c in cols)  # type: ignore[return-value]


class Basis(NamedTuple):
    """t (num,) s; W, Wd, Wdd (num, n) on t; horizon T in s (read-only float64)."""

    t: np.ndarray
    W: np.ndarray
    Wd: np.ndarray
    Wdd: np.ndarray
    horizon: float

    @property
    def num_coefficients(self) -> int:
        return self.W.shape[1]


@functools.lru_cache(maxsize=16)
def basis(basis_config: BasisConfig = BasisConfig()) -> Basis:
    """The sampled basis of ``basis_config`` from the formula (cached, read-only)."""
    T = float(basis_config.horizon)
    t = np.linspace(0.0, T, basis_config.num_samples)
    mats = bernstein_from_formula(basis_config.degree, T, t)
    for m in (t,) + mats:
        m.setflags(write=False)
    return Basis(t, *mats, T)


# ------------------------------------------------------------------------------ boundary
@functools.lru_cache(maxsize=16)
def equality_matrix(basis_config: BasisConfig = BasisConfig(),
                    behaviour_config: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """A (me, 2n): rows x(0), xd(0), xdd(0) on c_x; y(0), yd(0), ydd(0) [, yd(T)] on c_y."""
    B = basis(basis_config)
    n = B.num_coefficients
    z = np.zeros(n)
    rows = [np.concatenate([B.W[0], z]), np.concatenate([B.Wd[0], z]), np.concatenate([B.Wdd[0], z]),
            np.concatenate([z, B.W[0]]), np.concatenate([z, B.Wd[0]]), np.concatenate([z, B.Wdd[0]])]
    if behaviour_config.terminal_lateral_velocity:
        rows.append(np.concatenate([z, B.Wd[-1]]))
    A = np.stack(rows)
    A.setflags(write=False)
    return A


def equality_rhs(ego, behaviour_config: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """b (me,) = [0, vx, ax, 0, vy, ay (, 0)] for ego (4,) [vx, vy, ax, ay] (m/s, m/s^2)."""
    vx, vy, ax, ay = np.asarray(ego, dtype=np.float64).reshape(4)
    b = [0.0, vx, ax, 0.0, vy, ay]
    if behaviour_config.terminal_lateral_velocity:
        b.append(0.0)
    return np.array(b, dtype=np.float64)


# ------------------------------------------------------------------------------ obstacles
def obstacle_centres(scene, t) -> tuple[np.ndarray, np.ndarray]:
    """Centres (x_o, y_o), each (k, num) in m, of the k obstacles with mask == 1 at times t
    (num,) s, each moving at its constant velocity: x_o = x + vx t, y_o = y + vy t."""
    obs = np.asarray(scene.obstacles, dtype=np.float64).reshape(-1, 4)
    real = obs[np.asarray(scene.mask, dtype=np.float64).reshape(-1) > 0.5]
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    x, y, vx, vy = (real[:, i][:, None] for i in range(4))
    return x + vx * t[None, :], y + vy * t[None, :]


# ------------------------------------------------------------------------------ constraints
class ConstraintValues(NamedTuple):
    """Constraint values g (<= 0 is feasible) per group and their Jacobians w.r.t. xi.

    obstacle (k, num); speed_max, acceleration, lane_upper, lane_lower (num,); speed_min
    (num,) when v_min > 0, else (0,); ``jacobians[name]`` has shape ``value.shape + (2n,)``;
    equality (me,) = A xi - b (m, m/s, m/s^2). Units: the module docstring.
    """

    obstacle: np.ndarray
    speed_max: np.ndarray
    speed_min: np.ndarray
    acceleration: np.ndarray
    lane_upper: np.ndarray
    lane_lower: np.ndarray
    jacobians: dict
    equality: np.ndarray = np.zeros(0)
    equality_scale: float = 1.0

    @property
    def max_violation(self) -> float:
        """max over all inequality rows of max(g, 0), in each row's own unit (0 when feasible)."""
        g = self.stacked()[0]
        return float(np.max(np.maximum(g, 0.0))) if g.size else 0.0

    @property
    def equality_defect(self) -> float:
        """max |A xi - b| / max(1, max |b|): the boundary equalities' relative defect."""
        return float(np.max(np.abs(self.equality)) / self.equality_scale) if self.equality.size else 0.0

    def group_violations(self) -> dict[str, float]:
        """{group: max(g, 0) over its rows} for every non-empty group, plus "equality"."""
        out = {name: float(np.max(np.maximum(getattr(self, name), 0.0)))
               for name in GROUPS if getattr(self, name).size}
        out["equality"] = self.equality_defect
        return out

    def stacked(self) -> tuple[np.ndarray, np.ndarray, list]:
        """(g (M,), J (M, 2n), labels [(group, index tuple)]) over all inequality rows, GROUPS order."""
        gs, js, labels = [], [], []
        for name in GROUPS:
            val = getattr(self, name)
            if val.size == 0:
                continue
            gs.append(val.reshape(-1))
            js.append(self.jacobians[name].reshape(val.size, -1))
            labels += [(name, idx) for idx in np.ndindex(val.shape)]
        if not gs:
            return np.zeros(0), np.zeros((0, 0)), []
        return np.concatenate(gs), np.concatenate(js), labels


def _norm_and_jac(u, v, M):
    """||(u, v)|| (num,) and its Jacobian (num, 2n) for u = M c_x, v = M c_y."""
    s = np.hypot(u, v)
    ok = s > _TINY_NORM
    cu = np.where(ok, u / np.where(ok, s, 1.0), 1.0)
    cv = np.where(ok, v / np.where(ok, s, 1.0), 0.0)
    return s, np.concatenate([cu[:, None] * M, cv[:, None] * M], axis=1)


def constraint_values(xi, scene, config: ProjectionConfig = ProjectionConfig(), *,
                      basis_config: BasisConfig = BasisConfig(),
                      behaviour_config: BehaviourConfig = BehaviourConfig()) -> ConstraintValues:
    """Every constraint of the projection at xi (2n,) in ``scene``, from the definitions."""
    B = basis(basis_config)
    n = B.num_coefficients
    xi = np.asarray(xi, dtype=np.float64).reshape(-1)
    cx, cy = xi[:n], xi[n:]
    x, y = B.W @ cx, B.W @ cy
    xo, yo = obstacle_centres(scene, B.t)
    a2, b2 = float(config.problem.ellipse_a) ** 2, float(config.problem.ellipse_b) ** 2
    dx, dy = x[None, :] - xo, y[None, :] - yo
    g_obs = 1.0 - dx**2 / a2 - dy**2 / b2
    j_obs = np.concatenate([(-2.0 * dx / a2)[..., None] * B.W[None], (-2.0 * dy / b2)[..., None] * B.W[None]],
                           axis=-1)
    speed, j_speed = _norm_and_jac(B.Wd @ cx, B.Wd @ cy, B.Wd)
    acc, j_acc = _norm_and_jac(B.Wdd @ cx, B.Wdd @ cy, B.Wdd)
    if config.problem.v_min > 0:
        g_vmin, j_vmin = float(config.problem.v_min) - speed, -j_speed
    else:
        g_vmin, j_vmin = np.zeros(0), np.zeros((0, 2 * n))
    lower, upper = (float(v) for v in np.asarray(scene.lanes, dtype=np.float64).reshape(2))
    j_up = np.concatenate([np.zeros_like(B.W), B.W], axis=1)
    b = equality_rhs(scene.ego, behaviour_config)
    return ConstraintValues(
        obstacle=g_obs, speed_max=speed - float(config.problem.v_max), speed_min=g_vmin,
        acceleration=acc - float(config.problem.a_max), lane_upper=y - upper, lane_lower=lower - y,
        jacobians={"obstacle": j_obs, "speed_max": j_speed, "speed_min": j_vmin,
                   "acceleration": j_acc, "lane_upper": j_up, "lane_lower": -j_up},
        equality=equality_matrix(basis_config, behaviour_config) @ xi - b,
        equality_scale=max(1.0, float(np.max(np.abs(b)))),
    )


# ------------------------------------------------------------------------------ verdicts
class Verdict(NamedTuple):
    """The judge's verdict on one answer.

    feasible: finite, every inequality row within ``violation_tol`` (its own unit) and the
    boundary equalities within ``equality_tol`` (relative); violation: max inequality
    violation; equality: relative boundary defect; groups: {group: max violation};
    objective: 1/2 ||xi - xi*||^2 (m^2; NaN without xi*).
    """

    feasible: bool
    violation: float
    equality: float
    groups: dict
    objective: float
    violation_tol: float
    equality_tol: float


def tolerances(dtype: str = "float64") -> tuple[float, float]:
    """(violation, equality) tolerances of the judge for answers computed in ``dtype``."""
    name = np.dtype(dtype).name
    if name not in TOL.JUDGE_VIOLATION:
        raise ValueError(f"no judge tolerances for dtype {name!r}; use float32 or float64")
    return TOL.JUDGE_VIOLATION[name], TOL.JUDGE_EQUALITY[name]


def judge(xi, scene, config: ProjectionConfig = ProjectionConfig(), *, dtype: str = "float64", xi_star=None,
          basis_config: BasisConfig = BasisConfig(),
          behaviour_config: BehaviourConfig = BehaviourConfig()) -> Verdict:
    """Verdict on xi (2n,) in ``scene`` under ``config``'s limits, with the tolerances of an
    answer computed in ``dtype`` (float64 or float32)."""
    v_tol, e_tol = tolerances(dtype)
    xi = np.asarray(xi, dtype=np.float64).reshape(-1)
    obj = 0.5 * float(np.sum((xi - np.asarray(xi_star, np.float64).reshape(-1)) ** 2)) if xi_star is not None \
        else float("nan")
    if not np.all(np.isfinite(xi)):
        return Verdict(False, float("inf"), float("inf"), {}, float("nan"), v_tol, e_tol)
    cv = constraint_values(xi, scene, config, basis_config=basis_config, behaviour_config=behaviour_config)
    groups = cv.group_violations()
    viol, eq = cv.max_violation, cv.equality_defect
    return Verdict(bool(viol <= v_tol and eq <= e_tol), viol, eq, groups, obj, v_tol, e_tol)


def judge_batch(xi, scene, config: ProjectionConfig = ProjectionConfig(), *, dtype: str = "float64",
                xi_star=None, basis_config: BasisConfig = BasisConfig(),
                behaviour_config: BehaviourConfig = BehaviourConfig()) -> list[Verdict]:
    """``judge`` for each row of xi (B, 2n) (xi_star (B, 2n) or None), one scene."""
    xi = np.asarray(xi, np.float64).reshape(-1, 2 * basis_config.num_coefficients)
    stars = [None] * xi.shape[0] if xi_star is None else np.asarray(xi_star, np.float64).reshape(xi.shape)
    return [judge(x, scene, config, dtype=dtype, xi_star=s, basis_config=basis_config,
                  behaviour_config=behaviour_config) for x, s in zip(xi, stars)]


# ------------------------------------------------------------------------------ behavioural QP
@functools.lru_cache(maxsize=8)
def qp_cost_matrices(basis_config: BasisConfig = BasisConfig(),
                     behaviour_config: BehaviourConfig = BehaviourConfig()) -> tuple[np.ndarray, np.ndarray]:
    """(Q (2n, 2n), L (2n, 2m)) of the behavioural QP's cost 1/2 xi^T Q xi + (L p)^T xi + const,
    expanded from its definition (reference-facts.md, paper eq. 3-4):

        x:  w ||Wdd c_x||^2 + sum_s ||Wdd_s c_x - kappa (Wd_s c_x - v_s)||^2
        y:  w ||Wdd c_y||^2 + sum_s ||Wdd_s c_y - kp (W_s c_y - y_s) - kv Wd_s c_y||^2

    with W_s the rows of segment s (consecutive equal blocks of the samples)."""
    B = basis(basis_config)
    cfg = behaviour_config
    n, m, num = B.num_coefficients, cfg.num_segments, B.t.size
    segments = np.array_split(np.arange(num), m)
    w, k, kp, kv = cfg.smoothness_weight, cfg.speed_gain, cfg.lateral_position_gain, cfg.lateral_velocity_gain
    Q = np.zeros((2 * n, 2 * n))
    L = np.zeros((2 * n, 2 * m))
    Q[:n, :n] += 2 * w * B.Wdd.T @ B.Wdd
    Q[n:, n:] += 2 * w * B.Wdd.T @ B.Wdd
    for j, rows in enumerate(segments):
        Dx = B.Wdd[rows] - k * B.Wd[rows]  # residual Dx c_x + k v_j
        Dy = B.Wdd[rows] - kp * B.W[rows] - kv * B.Wd[rows]  # residual Dy c_y + kp y_j
        Q[:n, :n] += 2 * Dx.T @ Dx
        Q[n:, n:] += 2 * Dy.T @ Dy
        L[:n, j] += 2 * k * Dx.sum(axis=0)
        L[n:, m + j] += 2 * kp * Dy.sum(axis=0)
    for a in (Q, L):
        a.setflags(write=False)
    return Q, L
