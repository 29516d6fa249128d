"""Hypothesis strategies for scenes and behavioural inputs.

Every scene is built with ``diffproj.scene.make_scene`` from a handful of bounded float
draws (metres, m/s, m/s^2; never NaN or inf), so Hypothesis shrinks failures to small,
readable numbers. Generated scenes are ``GeneratedScene`` objects: ordinary ``Scene``
NamedTuples (they work with jit, vmap and the solver) whose ``repr`` is the scene in the
project's JSON exchange format (``docs/scene-format.md``). A falsifying example
therefore prints as a scene object that can be pasted into a scene file and replayed with
any tool; ``note_scene`` does the same for scenes built inside a test.

Road model (road-aligned frame, ego at the origin): a two-lane road lets the ego centre
move in [-3, 3] m about the road centre, a four-lane one in [-7, 7] m (outermost lane
centre +- 1 m); the ego sits anywhere in that band, so lanes = (-h - e, h - e) for a road
offset e in [-h, h]. Neighbours sit on the road, -60..100 m ahead, at 0..30 m/s.

Public strategies: ``scenes`` (any scene, corners included), ``feasible_scenes`` (the
t = 0 state satisfies every constraint), ``cruise_scenes`` (the whole problem is feasible:
driving straight on at the current speed collides with nothing), ``behaviours`` (inputs
p) and ``scene_specs`` (a scene with inputs matched to its lanes).

Every scene, half of the time, has its neighbours in random slots (a non-prefix mask)
with finite junk in the masked slots (``_scrambled``); ``projection_configs`` draws the
solver configs, v_min > 0 included.

Adversarial corners (drawn about half of the time, via ``st.one_of``):
  zero-speed (ego at rest, zero acceleration), zero-acceleration, duplicate obstacles,
  oncoming (an obstacle ahead moving backwards at 15-40 m/s), degenerate-lanes (upper =
  lower + 1e-9..1e-3 m, the ego between them), and, only when infeasible
  scenes are allowed: obstacle-at-ego (an obstacle centred exactly on the ego at t = 0),
  overlap (an obstacle whose ellipse contains the ego at t = 0), over-speed (|v| > v_max),
  over-acceleration (|a| > a_max) and outside-lanes (0 not inside the lane bounds).
"""

from __future__ import annotations

import json
import math
from typing import Any, Sequence

import numpy as np
from hypothesis import note
from hypothesis import strategies as st

from diffproj.basis import make_basis
from diffproj.config import BasisConfig, ProjectionConfig
from diffproj.feasibility import infeasibility_reasons
from diffproj.obstacles import predict_obstacles
from diffproj.scene import Scene, make_scene
from diffproj.scene_json import SceneSpec, scene_to_json

#: half-width (m) of the band the ego centre may occupy, per road kind
LANE_HALF_WIDTH = {"two": 3.0, "four": 7.0}
#: longitudinal range (m) of neighbours relative to the ego
OBSTACLE_X_RANGE = (-60.0, 100.0)
#: speed range (m/s) of ordinary neighbours
OBSTACLE_SPEED_RANGE = (0.0, 30.0)
#: feasible scenes keep every neighbour at normalised ellipse radius >= 1 + this at t = 0
FEASIBILITY_MARGIN = 0.02

FEASIBLE_CORNERS = ("zero-speed", "zero-acceleration", "duplicates", "oncoming", "degenerate-lanes")
#: degenerate lanes: upper - lower drawn in this range (m), the ego inside
DEGENERATE_LANE_WIDTH = (1e-9, 1e-3)
#: masked (empty) slots are filled with finite junk up to this magnitude
GARBAGE_RANGE = 1e3
INFEASIBLE_CORNERS = ("obstacle-at-ego", "overlap", "over-speed", "over-acceleration", "outside-lanes")
_OBSTACLE_CORNERS = {"duplicates": 2, "oncoming": 1, "obstacle-at-ego": 1, "overlap": 1}


# ------------------------------------------------------------------------------------------
# printable wrappers


def _plain_spec(name: str, scene: Scene, behaviour=None) -> SceneSpec:
    """SceneSpec of float64 NumPy arrays; behaviour p (2m,) or (B, 2m) becomes (B, 2m)."""
    plain = Scene(*(np.asarray(a, dtype=np.float64) for a in scene))
    beh = None
    if behaviour is not None:
        beh = np.asarray(behaviour, dtype=np.float64)
        beh = beh.reshape(-1, beh.shape[-1])
    return SceneSpec(name=name, scene=plain, behaviour=beh)


def _spec_json(name: str, scene: Scene, behaviour=None) -> str:
    return json.dumps(scene_to_json(_plain_spec(name, scene, behaviour)))


class GeneratedScene(Scene):
    """A ``Scene`` that prints as its JSON exchange-format object; ``name`` labels its kind.

    Instances behave exactly like ``Scene`` (pytree, ``astype``, solver input); JAX
    transformations rebuild it without the name, which then reads "hypothesis".
    """

    name = "hypothesis"

    def to_json(self) -> dict[str, Any]:
        return scene_to_json(self.spec())

    def spec(self, behaviour=None) -> SceneSpec:
        """As a ``SceneSpec`` (float64), optionally with inputs p (2m,) or (B, 2m)."""
        return _plain_spec(self.name, self, behaviour)

    def __repr__(self) -> str:
        return _spec_json(self.name, self)

    def _repr_pretty_(self, p, cycle) -> None:  # Hypothesis' and IPython's printer
        p.text(repr(self))


class GeneratedSpec(SceneSpec):
    """A ``SceneSpec`` (scene + behavioural inputs (B, 2m)) that prints as its JSON object."""

    def __repr__(self) -> str:
        return _spec_json(self.name, self.scene, self.behaviour)

    def _repr_pretty_(self, p, cycle) -> None:
        p.text(repr(self))


def scene_json(scene: Scene, name: str | None = None, behaviour=None) -> str:
    """One-line JSON exchange-format object of a scene (and optional inputs p (2m,) or (B, 2m))."""
    label = name or getattr(scene, "name", None) or "scene"
    return _spec_json(label, scene, behaviour)


def note_scene(scene: Scene, behaviour=None, name: str | None = None) -> None:
    """``hypothesis.note`` the scene (and inputs) as JSON, shown with a falsifying example."""
    note(scene_json(scene, name, behaviour))


# ------------------------------------------------------------------------------------------
# feasibility at t = 0


def start_violations(scene: Scene, config: ProjectionConfig = ProjectionConfig()) -> list[str]:
    """Reasons why the ego state at t = 0 violates a projection constraint (empty: feasible).

    The one check diffproj itself uses, ``diffproj.feasibility.infeasibility_reasons``: lower
    <= 0 <= upper, v_min <= |(vx, vy)| <= v_max, |(ax, ay)| <= a_max, and the ego not
    strictly inside an active ellipse ((x/a)^2 + (y/b)^2 < 1 is a violation; on the ellipse
    the constraint holds with equality, so it is feasible).
    """
    return infeasibility_reasons(scene, config)


def is_feasible_at_start(scene: Scene, config: ProjectionConfig = ProjectionConfig()) -> bool:
    """True when ``start_violations`` finds nothing."""
    return not start_violations(scene, config)


def cruise_conflicts(scene: Scene, config: ProjectionConfig = ProjectionConfig(),
                     basis_config: BasisConfig = BasisConfig(), margin: float = FEASIBILITY_MARGIN) -> np.ndarray:
    """(K,) bool: active obstacles that come within the ellipse (normalised radius 1 + margin)
    of the cruise trajectory x = vx t, y = 0 at some sample time of the horizon."""
    t = make_basis(basis_config).t
    obs = np.asarray(scene.obstacles, dtype=np.float64)
    vx = float(np.asarray(scene.ego, dtype=np.float64)[0])
    ox, oy = predict_obstacles(obs, t)
    dx = vx * t[None, :] - ox
    dy = -oy
    r2 = (dx / config.problem.ellipse_a) ** 2 + (dy / config.problem.ellipse_b) ** 2
    return np.any(r2 <= (1.0 + margin) ** 2, axis=1) & (np.asarray(scene.mask) > 0)


def _push_outside(x: float, y: float, config: ProjectionConfig) -> tuple[float, float]:
    """Move (x, y) radially (normalised coordinates) to radius >= 1 + margin; (0, 0) goes to +x."""
    a, b = config.problem.ellipse_a, config.problem.ellipse_b
    target = 1.0 + FEASIBILITY_MARGIN
    r = math.hypot(x / a, y / b)
    if r >= target:
        return x, y
    if r < 1e-9:
        return a * target, 0.0
    return x * target / r, y * target / r


# ------------------------------------------------------------------------------------------
# building blocks


def _floats(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def _road(draw, kinds: Sequence[str]) -> tuple[str, float, float]:
    """(kind, lower, upper) with the ego anywhere in the band of that road kind."""
    kind = draw(st.sampled_from(tuple(kinds)))
    half = LANE_HALF_WIDTH[kind]
    offset = draw(_floats(-half, half))  # ego position about the road centre
    return kind, -half - offset, half - offset


@st.composite
def _ego(draw, config: ProjectionConfig) -> tuple[float, float, float, float]:
    """Ego [vx, vy, ax, ay]: speed within [0, v_max], |vy| <= 1, |ax| <= 4, |ay| <= 1."""
    vy = draw(_floats(-1.0, 1.0))
    vx = draw(_floats(0.0, math.sqrt(config.problem.v_max ** 2 - vy ** 2)))
    ax = draw(_floats(-4.0, 4.0))
    ay = draw(_floats(-1.0, 1.0))
    return vx, vy, ax, ay


@st.composite
def _obstacle(draw, lower: float, upper: float, feasible: bool, config: ProjectionConfig):
    """A neighbour [x, y, vx, vy] on the road; pushed out of the ego's ellipse if feasible."""
    x = draw(_floats(*OBSTACLE_X_RANGE))
    y = draw(_floats(lower, upper))
    vx = draw(_floats(*OBSTACLE_SPEED_RANGE))
    vy = draw(_floats(-1.0, 1.0))
    if feasible:
        x, y = _push_outside(x, y, config)
    return (x, y, vx, vy)


@st.composite
def _scene(draw, corner: str, kinds: Sequence[str], min_obstacles: int, max_obstacles: int,
           feasible: bool, config: ProjectionConfig) -> GeneratedScene:
    kind, lower, upper = draw(_road(kinds))
    ego = list(draw(_ego(config)))
    special: list[tuple[float, float, float, float]] = []

    if corner == "zero-speed":
        ego = [0.0, 0.0, 0.0, 0.0]
    elif corner == "zero-acceleration":
        ego[2] = ego[3] = 0.0
    elif corner == "duplicates":
        copies = draw(st.integers(2, max_obstacles))
        special = [draw(_obstacle(lower, upper, feasible, config))] * copies
    elif corner == "oncoming":
        special = [(draw(_floats(10.0, 100.0)), draw(_floats(-1.0, 1.0)),
                    draw(_floats(-40.0, -15.0)), 0.0)]
    elif corner == "obstacle-at-ego":
        moving_with_ego = draw(st.booleans())
        velocity = (ego[0], ego[1]) if moving_with_ego else (draw(_floats(*OBSTACLE_SPEED_RANGE)), 0.0)
        special = [(0.0, 0.0, *velocity)]
    elif corner == "overlap":
        a, b = config.problem.ellipse_a, config.problem.ellipse_b
        special = [(draw(_floats(-0.7 * a, 0.7 * a)), draw(_floats(-0.7 * b, 0.7 * b)),
                    draw(_floats(*OBSTACLE_SPEED_RANGE)), draw(_floats(-1.0, 1.0)))]
    elif corner == "degenerate-lanes":
        width = draw(_floats(*DEGENERATE_LANE_WIDTH))
        share = draw(_floats(0.0, 1.0))
        lower, upper = -share * width, (1.0 - share) * width
        if upper <= lower:
            upper = lower + DEGENERATE_LANE_WIDTH[0]
    elif corner == "over-speed":
        ego[0] = draw(_floats(config.problem.v_max * 1.001, config.problem.v_max + 5.0))
    elif corner == "over-acceleration":
        ego[2] = -draw(_floats(config.problem.a_max * 1.001, config.problem.a_max + 4.0))
    elif corner == "outside-lanes":
        shift = draw(_floats(0.1, 2.0)) * draw(st.sampled_from((1.0, -1.0)))
        width = upper - lower
        lower, upper = (shift, shift + width) if shift > 0 else (shift - width, shift)
    elif corner != "regular":
        raise ValueError(f"unknown corner {corner!r}")

    free_min = max(0, min_obstacles - len(special))
    free_max = max_obstacles - len(special)
    others = draw(st.lists(_obstacle(lower, upper, feasible, config), min_size=free_min, max_size=free_max))
    obstacles = special + others  # the corner's obstacles come first (easy to spot in the JSON)
    v_des = draw(_floats(0.0, config.problem.v_max))
    name = f"hyp-{kind}-lane-{corner}"
    scene = make_scene(lanes=(lower, upper), ego=tuple(ego), obstacles=obstacles, v_des=v_des,
                       max_obstacles=config.problem.max_obstacles, name=name)
    out = GeneratedScene(*draw(_scrambled(scene)))
    out.name = name
    return out


@st.composite
def _scrambled(draw, scene: Scene) -> Scene:
    """Half of the time: the real neighbours moved to random slots (a non-prefix mask) and
    the empty slots filled with finite junk, which every consumer must ignore."""
    if not draw(st.booleans()):
        return scene
    k = np.asarray(scene.mask).shape[0]
    order = np.asarray(draw(st.permutations(list(range(k)))))
    obs = np.asarray(scene.obstacles, dtype=np.float64)[order]
    mask = np.asarray(scene.mask, dtype=np.float64)[order]
    junk = draw(st.lists(_floats(-GARBAGE_RANGE, GARBAGE_RANGE), min_size=4 * k, max_size=4 * k))
    obs = np.where(mask[:, None] > 0, obs, np.asarray(junk).reshape(k, 4))
    return scene._replace(obstacles=obs, mask=mask)


# ------------------------------------------------------------------------------------------
# public strategies


def scenes(min_obstacles: int = 0, max_obstacles: int = 10, lanes: Sequence[str] = ("two", "four"), *,
           feasible: bool = False, adversarial: bool = True,
           config: ProjectionConfig = ProjectionConfig()) -> st.SearchStrategy[GeneratedScene]:
    """Strategy of ``GeneratedScene`` with between min_obstacles and max_obstacles neighbours.

    lanes: road kinds to draw from ("two": ego band +-3 m, "four": +-7 m).
    feasible: only scenes whose t = 0 state satisfies every constraint (see
    ``start_violations``); neighbours that would contain the ego are pushed radially out.
    adversarial: also draw the corner cases listed in the module docstring (about half of
    the examples); corners that need more obstacle slots than allowed are left out.
    config: supplies the ellipse, v_max, a_max and the number of slots (max_obstacles).
    """
    if not 0 <= min_obstacles <= max_obstacles <= config.problem.max_obstacles:
        raise ValueError(f"need 0 <= min_obstacles <= max_obstacles <= {config.problem.max_obstacles}, "
                         f"got {min_obstacles}, {max_obstacles}")
    unknown = sorted(set(lanes) - set(LANE_HALF_WIDTH))
    if unknown or not lanes:
        raise ValueError(f"lanes must be a non-empty subset of {sorted(LANE_HALF_WIDTH)}, got {lanes!r}")

    def build(corner: str) -> st.SearchStrategy[GeneratedScene]:
        return _scene(corner, tuple(lanes), min_obstacles, max_obstacles, feasible, config)

    regular = build("regular")
    if not adversarial:
        return regular
    corners = FEASIBLE_CORNERS if feasible else FEASIBLE_CORNERS + INFEASIBLE_CORNERS
    usable = tuple(c for c in corners if _OBSTACLE_CORNERS.get(c, 0) <= max_obstacles)
    # one composite for all corners, so that st.one_of (which flattens nested one_ofs and
    # picks a branch uniformly) draws regular scenes and corner cases equally often
    corner_cases = st.sampled_from(usable).flatmap(build)
    return st.one_of(regular, corner_cases)


def feasible_scenes(min_obstacles: int = 0, max_obstacles: int = 10, lanes: Sequence[str] = ("two", "four"),
                    *, adversarial: bool = True,
                    config: ProjectionConfig = ProjectionConfig()) -> st.SearchStrategy[GeneratedScene]:
    """``scenes(..., feasible=True)``: every scene satisfies all constraints at t = 0."""
    return scenes(min_obstacles, max_obstacles, lanes, feasible=True, adversarial=adversarial, config=config)


def _to_cruise(scene: GeneratedScene, config: ProjectionConfig, basis_config: BasisConfig) -> GeneratedScene:
    """Ego set to (vx, 0, 0, 0); obstacles that conflict with the cruise x = vx t dropped."""
    ego = np.asarray(scene.ego, dtype=np.float64)
    cruising = scene._replace(ego=np.array([ego[0], 0.0, 0.0, 0.0]))
    keep = (np.asarray(scene.mask) > 0) & ~cruise_conflicts(cruising, config, basis_config)
    name = f"{scene.name}-cruise"
    out = GeneratedScene(*make_scene(lanes=tuple(np.asarray(scene.lanes, dtype=np.float64)),
                                     ego=tuple(cruising.ego), obstacles=np.asarray(scene.obstacles)[keep],
                                     v_des=float(np.asarray(scene.v_des)), max_obstacles=config.problem.max_obstacles,
                                     name=name))
    out.name = name
    return out


def cruise_scenes(min_obstacles: int = 0, max_obstacles: int = 10, lanes: Sequence[str] = ("two", "four"), *,
                  adversarial: bool = True, config: ProjectionConfig = ProjectionConfig(),
                  basis_config: BasisConfig = BasisConfig()) -> st.SearchStrategy[GeneratedScene]:
    """Scenes whose whole planning problem is feasible, with a known witness.

    From ``feasible_scenes``: the ego drives straight (vy = ax = ay = 0) and neighbours whose
    path comes near the cruise trajectory x = vx t, y = 0 at any sample time are dropped,
    so that trajectory satisfies every constraint at every sample (a feasible point of the
    projection exists). Scenes left with fewer than min_obstacles neighbours are rejected.
    """
    base = feasible_scenes(0, max_obstacles, lanes, adversarial=adversarial, config=config)

    def rescramble(s: GeneratedScene) -> st.SearchStrategy[GeneratedScene]:
        def wrap(scene: Scene) -> GeneratedScene:
            out = GeneratedScene(*scene)
            out.name = s.name
            return out
        return _scrambled(s).map(wrap)

    return base.map(lambda s: _to_cruise(s, config, basis_config)).filter(
        lambda s: int(np.sum(s.mask)) >= min_obstacles).flatmap(rescramble)


def behaviours(scene: Scene | None = None, *, lanes: tuple[float, float] | None = None,
               speeds: tuple[float, float] = (0.0, 35.0), offset_margin: float = 0.0,
               num_segments: int = 4) -> st.SearchStrategy[np.ndarray]:
    """Strategy of behavioural inputs p (2 num_segments,) float64 = [v_1.. (m/s), y_1.. (m)].

    Offsets span the scene's lane bounds (or ``lanes``; default (-7, 7) m), widened by
    ``offset_margin`` m on each side; speeds lie in ``speeds`` (m/s).
    """
    if scene is not None:
        lo, hi = (float(v) for v in np.asarray(scene.lanes, dtype=np.float64))
    elif lanes is not None:
        lo, hi = float(lanes[0]), float(lanes[1])
    else:
        lo, hi = -7.0, 7.0
    lo, hi = lo - offset_margin, hi + offset_margin
    speed = _floats(float(speeds[0]), float(speeds[1]))
    offset = _floats(lo, hi)
    return st.tuples(st.tuples(*[speed] * num_segments), st.tuples(*[offset] * num_segments)).map(
        lambda so: np.array(so[0] + so[1], dtype=np.float64))


def scene_specs(scene_strategy: st.SearchStrategy[Scene] | None = None, *, min_behaviours: int = 1,
                max_behaviours: int = 1, **behaviour_kwargs: Any) -> st.SearchStrategy[GeneratedSpec]:
    """Strategy of ``GeneratedSpec``: a scene with behavioural inputs (B, 2m) matched to its lanes
    (``behaviour`` is None when B = 0 is drawn).

    scene_strategy defaults to ``scenes()``; behaviour_kwargs go to ``behaviours``.
    """
    base = scenes() if scene_strategy is None else scene_strategy

    def with_inputs(scene: Scene) -> st.SearchStrategy[GeneratedSpec]:
        rows = st.lists(behaviours(scene, **behaviour_kwargs), min_size=min_behaviours, max_size=max_behaviours)
        name = getattr(scene, "name", "hypothesis")
        plain = Scene(*(np.asarray(a, dtype=np.float64) for a in scene))
        return rows.map(lambda r: GeneratedSpec(name=name, scene=plain, behaviour=np.stack(r) if r else None))

    return base.flatmap(with_inputs)


#: v_min values the projection-config strategy draws (m/s); each one compiles a solver
V_MIN_CHOICES = (0.0, 1.0)


def projection_configs(base: ProjectionConfig = ProjectionConfig()) -> st.SearchStrategy[ProjectionConfig]:
    """Projection configs with v_min drawn from V_MIN_CHOICES (v_min > 0 exercises the
    lower speed bound; a standing start is then infeasible at t = 0)."""
    return st.sampled_from(V_MIN_CHOICES).map(lambda v: base.replace(problem=base.problem.replace(v_min=v)))


def examples(n: int) -> int:
    """``n`` examples, or at least the loaded Hypothesis profile's max_examples when that
    profile asks for more than Hypothesis' default 100 (the verification profile of
    tests/conftest.py, 2000, which ``pytest -m verification`` loads)."""
    from hypothesis import settings

    floor = settings.default.max_examples
    return max(n, floor) if floor > 100 else n
