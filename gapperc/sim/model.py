"""The MuJoCo model of the robot in a world, built from the world's own parts (no second copy).

Robot (base_link at track height 0, x forward): a free body of 90 kg. Under it two capsules across
the width near the front and rear sprockets (radius 0.10 m) carry it on the floor, so the tracks ride
up a threshold and the body pitches. Above them, with ``hull="tracks"`` (the default), a track module
down each side (:data:`gapperc.robot.TRACK_WIDTH_M` wide, 0.01-0.41 m up, its ends rounded by the
belt's turn round each sprocket), the hull box between them up to 0.50 m and 5 cm shorter at each
end, and on each module's side the two sprocket hubs, 1.5 cm proud of the belt: the robot's widest
points, which a jamb struck off-centre catches. Each belt turn is a roller on a hinge, servoed to its
track's commanded speed, so that what it touches is dragged the way the belt runs: down the front, up
the rear (a track pushed against a jamb tries to climb it). ``hull="box"`` (the legacy model) is one
smooth box 1.40 x 0.78 x 0.40 m from 0.10 m up. Payload box on top (visual and lidar only: it is in
the raycaster's robot boxes too).

Leaves collide with the robot only (not with the jamb they hang on); their hinge range keeps them
on the exit side. Tracks, inside MuJoCo: two velocity servos (``track_left``, ``track_right``) push
along body x at y = ±0.39 m, so a speed difference turns the robot on the spot. A third velocity
servo along body y with control 0 (``lateral_grip``) is the tracks' lateral grip, and a dry friction
torque on the body's yaw the skid-steer turning resistance. The floor contact itself is nearly
frictionless (the tracks' rolling is modelled by the servos).

With ``contact_traction`` (the default) the servos' limits follow the ground: before every control
step :func:`track_limits` turns the normal load MuJoCo reports under each track (contact sensors
``load_SIDE_PART``: the contacts with each floor and threshold inside a box over that half of the
underside) into its traction
(at most μ_long × load, reached at ``slip_speed`` of slip), the lateral grip (μ_lat × load) and the
skid-steer moment (μ_lat × load × track length / 4; Wong, *Theory of Ground Vehicles*, ch. 7). A
lifted robot has no traction. Friction uses an elliptic cone with ``impratio`` 50, so a wedged hull
is held at the wall's μ. Without it (the ``legacy`` preset) the limits are the fixed
``track_force``, ``lateral_force`` and ``turn_friction``, as before 2026-12-20.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gapperc import robot
from gapperc.errors import ConfigError
from gapperc.world.world import World


MOTOR_FORCE_N = 600.0
"""Most force each track's drive can push with, N: ``RobotParams.motor_force``, and through the
0.20 m sprocket the belt turns' torque limit."""


@dataclass(frozen=True)
class RobotParams:
    """Every physical parameter of the robot model, documented in one place."""

    mass: float = robot.MASS_KG
    hull: str = "tracks"
    """The robot's collision shape: ``tracks`` (track modules with belts that drag what they touch,
    sprocket hubs, the hull between; the module docstring) or ``box`` (one smooth box, the legacy model)."""
    belt_gain: float = 500.0
    """Velocity servo gain of each belt turn (a sprocket's roller), N m s/rad: the belt keeps its speed
    against what it drags (a 60 N m drag slows its surface by 2.4 cm/s)."""
    belt_torque_limit: float | None = MOTOR_FORCE_N * robot.SPROCKET_RADIUS_M
    """Most torque each belt turn's servo gives, N m: the track's motor, ``motor_force`` × the 0.20 m
    sprocket radius, 120 N m. None: unlimited, what a belt drags limited only by the contact's friction
    (the model every figure until the belt fix of 2026-12-21 was measured under): a belt turn jammed against a jamb
    then drives the jam's force past 100 kN (docs/experiments.md, "a rolled jam holds 110 kN")."""
    belt_armature: float = 5.0
    """Inertia each belt turn's hinge adds to its roller, kg m²: the drive train's (motor rotor and
    gearbox) as the sprocket feels it. It keeps a torque-limited servo stable: saturated, the servo
    leaves MuJoCo's implicit damping, and on the bare 0.036 kg m² roller one step of 120 N m swings
    it by 33 rad/s, a chatter of ±33 rad/s (stable for armature > kv × timestep / 2 = 2.5)."""
    contact_traction: bool = True
    """Traction, lateral grip and turning resistance from each track's normal load (False: the fixed
    limits below, the model the figures before 2026-12-20 were measured under)."""
    ground_load: bool = True
    """A track's load is the normal force of the ground alone (floor and thresholds, :data:`GROUND`)
    under its half of the robot. False: MuJoCo touch sensors over each half of the underside, which
    count any contact there, so that a robot with its nose up a wall took the wall's push for load and
    drove with up to the motor's traction (the model every figure until 2026-12-22 was measured under:
    the ``belt-limited`` physics)."""
    mu_long: float = 0.9
    """Longitudinal friction coefficient of a track on the floor: its traction is at most μ_long × its load."""
    mu_lat: float = 0.6
    """Lateral friction coefficient: the lateral grip is μ_lat × load, the turning resistance μ_lat × load × L / 4."""
    track_length: float = robot.LENGTH_M
    """Length of each track's ground contact, m (the skid-steer moment's L)."""
    turn_scale: float = 1.0
    """Multiplier of the skid-steer moment (a worn or tight track turns harder than its lateral grip says)."""
    slip_speed: float = 0.03
    """Slip speed at which a track's traction (and the lateral grip) saturates, m/s: the slip model,
    traction = μ × load × min(1, slip / slip_speed)."""
    motor_force: float = MOTOR_FORCE_N
    """Most force each track's drive can push with, N (on a good floor the ground limits it first)."""
    impratio: float = 50.0
    """MuJoCo's frictional-to-normal impedance ratio: high keeps a wedged hull from creeping."""
    noslip_iterations: int = 0
    """MuJoCo's noslip iterations (a post-pass that removes the soft friction's creep)."""
    cone: str = "elliptic"
    """Friction cone (``elliptic``; ``pyramidal`` in the legacy model)."""
    wall_solimp: tuple[float, float, float] = (0.9, 0.95, 0.005)
    """MuJoCo solimp of the robot's contacts: softer than the legacy (0.95, 0.99, 0.001), whose wedge
    in a gap 5 mm too narrow pressed at 1.85 MN."""
    floor_solref: tuple[float, float] | None = (0.04, 1.0)
    """MuJoCo solref of the floor (time constant, damping ratio): soft enough that a spinning robot does
    not chatter on it (a 0.02 s floor makes the load under each track jump 300-1,500 N at 100 Hz).
    None: the default's (0.01, 1)."""
    track_gain: float = 2000.0
    """Legacy: velocity servo gain of each track, N per m/s of speed error."""
    track_force: float = 0.45 * robot.MASS_KG * 9.81
    """Legacy: traction of each track (μ_long 0.9 of half the weight), N."""
    lateral_gain: float = 2000.0
    lateral_force: float = 0.7 * robot.MASS_KG * 9.81
    """Legacy: lateral grip of the tracks (μ_lat 0.7 of the weight), N: more force and the robot slips."""
    turn_friction: float = 40.0
    """Legacy: dry friction torque against yaw (skid-steer turning resistance), N m."""
    floor_friction: float = 0.02
    """Sliding friction of the hull on the floor (the tracks' rolling)."""
    wall_friction: float = 0.6
    """Friction of walls, jambs, leaves and clutter against the robot."""
    leaf_mass: float = 30.0
    """Mass of a door leaf, kg (a solid-core interior door of 0.8 x 2.0 m: 25-35 kg)."""
    leaf_stiffness: float = 25.0
    """The door closer's spring, holding the leaf at its initial angle (a hold-open closer), N m/rad:
    pushed 0.5 rad further it pushes back with 12.5 N m, about 20 N at the leaf's middle."""
    leaf_damping: float = 40.0
    """The closer's hydraulic damping and the hinge's, N m s/rad: a leaf swung at 1 rad/s resists
    with 40 N m more."""
    leaf_friction: float = 3.0
    """Dry friction of the hinge and closer, N m: a leaf does not move under less torque."""
    payload_mass: float = 0.5
    """Mass of the payload box on top, kg."""
    payload_z: float = robot.HEIGHT_M + 0.125
    """Height of the payload's centre above base_link, m (a high, heavy payload tips the robot sooner)."""
    timestep: float = 0.01
    """Physics step, s (10 per 0.1 s control step; implicit integration keeps the servos stable)."""

    def __post_init__(self):
        if self.hull not in ("tracks", "box"):
            raise ConfigError(f"hull must be tracks or box, got {self.hull!r}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ConfigError(f"friction cone must be elliptic or pyramidal, got {self.cone!r}")
        for f in ("mu_long", "mu_lat", "track_length", "turn_scale", "slip_speed", "motor_force", "impratio"):
            if not getattr(self, f) > 0:
                raise ConfigError(f"physics {f} must be > 0, got {getattr(self, f)}")
        if self.belt_torque_limit is not None and not 0 < self.belt_torque_limit < float("inf"):
            raise ConfigError(f"physics belt_torque_limit must be a finite torque > 0 or None, "
                              f"got {self.belt_torque_limit}")
        if not 0 <= self.belt_armature < float("inf"):
            raise ConfigError(f"physics belt_armature must be a finite inertia >= 0, got {self.belt_armature}")


LEGACY = RobotParams(hull="box", contact_traction=False, ground_load=False, impratio=1.0, cone="pyramidal",
                     wall_solimp=(0.95, 0.99, 0.001), floor_solref=None, leaf_mass=15.0, leaf_stiffness=15.0,
                     leaf_damping=20.0, leaf_friction=0.0)
"""The first model: a smooth box for a hull, fixed traction whatever the load, 40 N m of turning
resistance, a pyramidal cone, leaves of 15 kg that a push of about 10 N swings."""


@dataclass(frozen=True)
class TrackLimits:
    """What the ground lets the tracks do at one instant (:func:`track_limits`)."""

    traction: tuple[float, float]
    """Most force of the left and right track, N."""
    gain: tuple[float, float]
    """Each track servo's gain, N per m/s of slip."""
    lateral: float
    """Lateral grip, N."""
    lateral_gain: float
    turn: float
    """Skid-steer resistance moment, N m."""


def track_limits(p: RobotParams, load) -> TrackLimits:
    """The tracks' limits under ``load`` (2,), the normal force on the left and right track, N."""
    left, right = (max(float(x), 0.0) for x in load)
    if not p.contact_traction:
        return TrackLimits((p.track_force,) * 2, (p.track_gain,) * 2, p.lateral_force, p.lateral_gain,
                           p.turn_friction)
    traction = tuple(min(p.motor_force, p.mu_long * n) for n in (left, right))
    total = left + right
    return TrackLimits(traction, tuple(p.mu_long * n / p.slip_speed for n in (left, right)), p.mu_lat * total,
                       p.mu_lat * total / p.slip_speed, p.turn_scale * p.mu_lat * total * p.track_length / 4)


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.ravel(v))


def _quat(rot: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → (w, x, y, z)."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, float).ravel())
    return q


FLOOR_SLAB_M = 0.02
"""A convex piece of a free-form mesh whose top is this close to the mesh's lowest point is floor:
the plane under the robot stands for it."""


def _mesh_geoms(world: World, part, p: RobotParams) -> tuple[list[str], list[str]]:
    """MJCF mesh assets and static geoms of a free-form part: its convex pieces (named
    ``PART#i``), less the floor slab."""
    import trimesh

    from gapperc.sim.decompose import convex_pieces

    start, count = part.faces
    sub = trimesh.Trimesh(world.mesh.vertices, world.mesh.faces[start:start + count], process=False)
    sub.remove_unreferenced_vertices()
    ground = float(world.mesh.bounds[0][2])
    assets, geoms = [], []
    for k, piece in enumerate(convex_pieces(sub)):
        if piece.bounds[1][2] <= ground + FLOOR_SLAB_M:
            continue
        name = f"{part.name}#{k}"
        faces = " ".join(map(str, np.ravel(piece.faces)))
        assets.append(f'<mesh name="{name}" vertex="{_fmt(piece.vertices)}" face="{faces}"/>')
        geoms.append(f'<geom name="{name}" type="mesh" mesh="{name}" friction="{p.wall_friction} 0.005 0.0001" '
                     'rgba="0.7 0.7 0.7 1"/>')
    return assets, geoms


GROUND = ("floor", "threshold")
"""The part kinds the robot stands and drives on; a contact with any other part is touching the world
(the ``robot_contacts`` sensor counts the robot's contacts, one ``ground_PART`` sensor each those
with a ground part)."""
LOAD_SLOTS = 8
"""Contacts each ``load_SIDE_PART`` sensor reports, the strongest first: a half of the underside has
2 with a floor or threshold (one end of each capsule; measured on `val`'s threshold doors), more only
where a track module or belt turn touches it too."""
BELTS = ("belt_front_left", "belt_rear_left", "belt_front_right", "belt_rear_right")
"""The belt turns of a ``tracks`` hull: bodies, hinges and servos (actuators 3-6), in this order."""
_CLEAR_M = 0.01
"""Gap under a track module and its belt turns: the capsules carry the robot on the floor."""
_HULL_INSET_M = 0.05
"""How far the hull's front and rear stand back from the belts' (the belts meet a wall first)."""
CAPSULE_X_M = robot.LENGTH_M / 2 - 0.13
"""The floor capsules' axes of a ``tracks`` hull lie at x = ±this, m: 3 cm further in than the box
hull's, so that above 0.1 m the belts lead."""


def _geom(name: str, kind: str, p: RobotParams, mass: float, **attrs) -> str:
    """A collision geom of the robot (collides with walls and leaves: contype 3)."""
    extra = " ".join(f'{k}="{v}"' for k, v in attrs.items())
    return (f'<geom name="{name}" type="{kind}" contype="3" conaffinity="3" mass="{mass:.3f}" {extra} '
            f'friction="{p.floor_friction} 0.005 0.0001" rgba="0.2 0.3 0.2 1"/>')


def _hull(p: RobotParams) -> str:
    """MJCF of the robot's collision geoms and belt bodies inside base_link (the module docstring)."""
    L, W, H, r = robot.LENGTH_M, robot.WIDTH_M, robot.HEIGHT_M, 0.10
    if p.hull == "box":
        return "".join([
            _geom("hull", "box", p, 0.8 * p.mass, size=f"{L / 2:.4f} {W / 2:.4f} {(H - r) / 2:.4f}",
                  pos=f"0 0 {r + (H - r) / 2:.4f}"),
            *(_geom(f"sprocket_{end}", "capsule", p, 0.1 * p.mass, size=r,
                    fromto=f"{x:.4f} {-W / 2 + r:.4f} {r} {x:.4f} {W / 2 - r:.4f} {r}")
              for end, x in (("front", L / 2 - r), ("rear", -L / 2 + r)))])
    R, xs, hub, proud = robot.SPROCKET_RADIUS_M, robot.SPROCKET_X_M, robot.HUB_SIZE_M, robot.HUB_PROTRUSION_M
    face, inner = W / 2 - proud, W / 2 - robot.TRACK_WIDTH_M
    armature = f' armature="{p.belt_armature:g}"' if p.belt_armature else ""
    zc, yc, hw = _CLEAR_M + R, (face + inner) / 2, (face - inner) / 2
    out = [_geom("hull", "box", p, 0.5 * p.mass, size=f"{L / 2 - _HULL_INSET_M:.4f} {inner:.4f} {(H - r) / 2:.4f}",
                 pos=f"0 0 {r + (H - r) / 2:.4f}")]
    out += [_geom(f"sprocket_{end}", "capsule", p, 0.05 * p.mass, size=r,
                  fromto=f"{x:.4f} {-face + r:.4f} {r} {x:.4f} {face - r:.4f} {r}")
            for end, x in (("front", CAPSULE_X_M), ("rear", -CAPSULE_X_M))]
    for side, sy in (("left", 1.0), ("right", -1.0)):
        out.append(_geom(f"track_{side}", "box", p, 0.15 * p.mass, size=f"{xs:.4f} {hw:.4f} {R:.4f}",
                         pos=f"0 {sy * yc:.4f} {zc:.4f}"))
        for end, sx in (("front", 1.0), ("rear", -1.0)):
            out.append(_geom(f"hub_{end}_{side}", "box", p, 0.005 * p.mass,
                             size=f"{hub / 2:.4f} {proud / 2:.4f} {hub / 2:.4f}",
                             pos=f"{sx * xs:.4f} {sy * (face + proud / 2):.4f} {zc:.4f}"))
            name = f"belt_{end}_{side}"
            out.append(f'<body name="{name}" pos="{sx * xs:.4f} {sy * yc:.4f} {zc:.4f}">'
                       f'<joint name="{name}" type="hinge" axis="0 1 0"{armature}/>'
                       + _geom(name, "cylinder", p, 0.02 * p.mass, size=R, fromto=f"0 {-hw:.4f} 0 0 {hw:.4f} 0")
                       + '</body>')
    return "".join(out)


def _belt_servos(p: RobotParams) -> str:
    """MJCF velocity servos of the belt turns (:data:`BELTS`), their torque limited to
    ``belt_torque_limit`` when it is set (``forcerange``; a saturated servo leaves the implicit
    integrator's damping, and ``belt_armature`` keeps it from chattering then)."""
    if p.hull == "box":
        return ""
    t = p.belt_torque_limit
    limit = "" if t is None else f' forcelimited="true" forcerange="{-t:g} {t:g}"'
    return "".join(f'<velocity name="{b}" joint="{b}" kv="{p.belt_gain:g}" ctrllimited="false"{limit}/>'
                   for b in BELTS)


def build_mjcf(world: World, params: RobotParams = RobotParams()) -> str:
    """MJCF XML of ``world`` (its box parts: static geoms; leaves: hinged bodies; a free-form mesh:
    its convex pieces, :mod:`gapperc.sim.decompose`) and the robot."""
    p = params
    static, leaves = [], []
    floor_sol = f'solref="{p.floor_solref[0]:g} {p.floor_solref[1]:g}" ' if p.floor_solref else ""
    assets = []
    for i, part in enumerate(world.parts):
        if part.kind == "mesh" or part.size is None:
            a, g = _mesh_geoms(world, part, p)
            assets += a
            static += g
            continue
        tf = np.asarray(part.transform, float)
        half = np.asarray(part.size) / 2
        fr = p.floor_friction if part.kind in ("floor", "threshold") else p.wall_friction
        if part.kind == "floor":  # the floor box's top face as a plane: the cheapest contact
            top = tf[:3, 3] + tf[:3, :3] @ np.array([0, 0, half[2]])
            static.append(f'<geom name="{part.name}" type="plane" size="{_fmt(half[:2])} 1" pos="{_fmt(top)}" '
                          f'{floor_sol}quat="{_fmt(_quat(tf[:3, :3]))}" friction="{fr} 0.005 0.0001" '
                          'rgba="0.5 0.5 0.5 1"/>')
            continue
        geom = (f'<geom name="{part.name}" type="box" size="{_fmt(half)}" pos="{_fmt(tf[:3, 3])}" '
                f'quat="{_fmt(_quat(tf[:3, :3]))}" friction="{fr} 0.005 0.0001" rgba="0.7 0.7 0.7 1"/>')
        if part.kind == "leaf":
            hp, axis, angle = part.hinge
            hp = np.asarray(hp)
            # body frame at the hinge with the leaf at its current angle: qpos 0 is the initial pose
            rel = tf[:3, 3] - hp
            sign = 1.0 if angle >= 0 else -1.0
            lo, hi = sorted((-angle, sign * np.pi - angle))  # the leaf stays on the exit side
            leaves.append(
                f'<body name="{part.name}" pos="{_fmt(hp)}">'
                f'<joint name="{part.name}_hinge" type="hinge" axis="{_fmt(axis)}" damping="{p.leaf_damping}" '
                f'stiffness="{p.leaf_stiffness}" frictionloss="{p.leaf_friction}" '
                f'range="{lo:.4f} {hi:.4f}" limited="true"/>'
                f'<geom name="{part.name}" type="box" size="{_fmt(half)}" pos="{_fmt(rel)}" '
                f'quat="{_fmt(_quat(tf[:3, :3]))}" mass="{p.leaf_mass}" friction="{p.wall_friction} 0.005 0.0001" '
                f'contype="2" conaffinity="2" '
                f'rgba="0.6 0.4 0.2 1"/></body>')
        else:
            static.append(geom)
    if not any(part.kind == "floor" for part in world.parts):  # a free-form scene stands on its lowest point
        static.append(f'<geom name="floor" type="plane" size="50 50 1" pos="0 0 {world.mesh.bounds[0][2]:.6g}" '
                      f'{floor_sol}friction="{p.floor_friction} 0.005 0.0001" rgba="0.5 0.5 0.5 1"/>')
    ground = [part.name for part in world.parts if part.kind in GROUND and part.size is not None]
    if not any(part.kind == "floor" for part in world.parts):
        ground.append("floor")
    on_ground = "".join(f'<contact name="ground_{g}" subtree1="base_link" geom2="{g}" data="found"/>' for g in ground)
    if p.ground_load:
        load = "".join(f'<contact name="load_{side}_{g}" site="load_{side}" geom2="{g}" num="{LOAD_SLOTS}" '
                       'data="force" reduce="maxforce"/>' for side in ("left", "right") for g in ground)
    else:
        load = '<touch name="load_left" site="load_left"/>\n    <touch name="load_right" site="load_right"/>'
    L, W, r = robot.LENGTH_M, robot.WIDTH_M, 0.10
    return f"""<mujoco model="gapperc_{world.name}">
  <compiler angle="radian"/>
  <option timestep="{p.timestep}" integrator="implicitfast" cone="{p.cone}" impratio="{p.impratio:g}"
          noslip_iterations="{p.noslip_iterations}"/>
  <default><geom condim="3" solref="0.01 1" solimp="{_fmt(p.wall_solimp)}"/></default>
  <asset>{''.join(assets)}</asset>
  <worldbody>
    {''.join(static)}
    {''.join(leaves)}
    <body name="base_link" pos="0 0 0">
      <freejoint name="root"/>
      {_hull(p)}
      <geom name="payload" type="box" size="0.35 0.30 0.125" pos="0 0 {p.payload_z}" mass="{p.payload_mass}" contype="0"
            conaffinity="0" rgba="0.3 0.3 0.3 1"/>
      <site name="track_left" pos="0 {W / 2:.4f} {r}"/>
      <site name="track_right" pos="0 {-W / 2:.4f} {r}"/>
      <site name="centre" pos="0 0 {r}"/>
      <site name="load_left" type="box" pos="0 {W / 4:.4f} 0" size="{L / 2:.4f} {W / 4:.4f} 0.07" rgba="0 0 0 0"/>
      <site name="load_right" type="box" pos="0 {-W / 4:.4f} 0" size="{L / 2:.4f} {W / 4:.4f} 0.07" rgba="0 0 0 0"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="track_left" site="track_left" gear="1 0 0 0 0 0" kv="{p.track_gain}"
              forcelimited="true" forcerange="{-p.track_force:.2f} {p.track_force:.2f}" ctrllimited="false"/>
    <velocity name="track_right" site="track_right" gear="1 0 0 0 0 0" kv="{p.track_gain}"
              forcelimited="true" forcerange="{-p.track_force:.2f} {p.track_force:.2f}" ctrllimited="false"/>
    <velocity name="lateral_grip" site="centre" gear="0 1 0 0 0 0" kv="{p.lateral_gain}"
              forcelimited="true" forcerange="{-p.lateral_force:.2f} {p.lateral_force:.2f}" ctrllimited="false"/>
    {_belt_servos(p)}
  </actuator>
  <sensor>
    {load}
    <contact name="robot_contacts" subtree1="base_link" data="found"/>{on_ground}
  </sensor>
</mujoco>
"""
