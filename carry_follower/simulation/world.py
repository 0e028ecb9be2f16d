"""A MuJoCo world: both robots on wheels and casters, and the load they carry.

The package's own plant integrates eq. 5, the model the controller predicts
with.  This world does not: each robot is a body on a free joint, standing
on two driven wheels (hinge joints with the wheel inertia as armature and
the viscous friction as damping, in contact with the floor at
``world.wheel_friction``) and two frictionless casters; the body pitches
under torque until a caster catches it.  The robots' values are the same
``robot.*`` parameters the controller's model is built from, so what
differs is the physics the model leaves out: wheel-floor contact and slip,
casters, pitch, and the load.

The load is a rigid bar resting on both robots: a ball joint holds it at
the leader's carry point, and its far end is a ball joint on a slide along
the bar, held to the follower's carry point.  The slide's travel is
``[D_min, D_max]``: inside the band the load rides; at either end of travel
it pulls or pushes both robots, and once that force exceeds
``world.breakaway_force`` the follower's end is let go (the load is
dropped; it hangs from the leader and drags on the floor).

The leader executes its Twist as the package's leader does
(:class:`~carry_follower.control.leader.LeaderModel`: velocity and
acceleration limits), here through its wheels: a speed servo with the
torque the commanded acceleration needs as feed-forward, up to
``world.leader_torque_max``, so the load's force shows in its motion too.
The follower's wheels take the torques the controller sends, saturated to
``robot.torque_min/max``; with no torque command (``None``) they are
braked (``world.brakes``) or roll free.

``mujoco`` is imported here and nowhere in the core: the module is loaded
only by the runs that ask for the world (``--world mujoco``).  Every state
is deterministic: the same inputs give the same numbers, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

try:
    import mujoco
except ImportError as exc:  # pragma: no cover - the message is the point
    raise ImportError(
        "the MuJoCo world needs the 'mujoco' package (pinned in "
        "requirements-world.txt; 'make setup' installs it): "
        f"{exc}") from None

from ..control.leader import LeaderModel
from ..params import Config

#: The smallest mass given to a body that must have one [kg].
MIN_MASS = 1e-3
#: A wheel's own mass [kg], taken out of the robot's; its rotational
#: inertia is the joint's armature (``robot.wheel_inertia``).
WHEEL_MASS = 0.01
#: Caster sphere radius [m], and how far behind and ahead of the axle.
CASTER_RADIUS = 0.02
CASTER_OFFSET = 0.12
#: Gap between a caster and the floor with the body level [m]: the wheels
#: carry the weight, a caster takes it when the body pitches.
CASTER_GAP = 0.002
#: Height of a robot body's centre of mass above the floor [m]: low (the
#: batteries in the base plate), so that a full-torque start moves little
#: of its weight from the wheels to the rear caster (the force that
#: accelerates it acts at the floor, this far below the centre of mass).
COM_HEIGHT = 0.02
#: A force at the slide's end smaller than this is no contact [N].
END_FORCE_EPS = 1e-6

ROBOTS = ("leader", "follower")


def world_xml(cfg: Config) -> str:
    """The MJCF model of the two robots and the load."""
    r, w = cfg.robot, cfg.world
    c = cfg.controller
    chassis_mass = max(MIN_MASS, r.mass - 2.0 * WHEEL_MASS)
    # yaw inertia about the rotation centre, less the wheels' share
    i_yaw = max(1e-6, r.yaw_inertia - 2.0 * WHEEL_MASS * r.half_track ** 2)
    # roll and pitch of a body about 0.3 x 0.25 x 0.1 m of that mass, at
    # least half the yaw inertia (the triangle inequality)
    i_roll = max(chassis_mass * (0.25 ** 2 + 0.1 ** 2) / 12.0, 0.5 * i_yaw)
    i_pitch = max(chassis_mass * (0.3 ** 2 + 0.1 ** 2) / 12.0, 0.5 * i_yaw)
    load_mass = max(2 * MIN_MASS, w.load_mass)
    # half the load's mass in the bar, half at the follower's end (both
    # robots carry it)
    bar_mass = 0.5 * load_mass
    end_mass = 0.5 * load_mass
    # carry point above the rotation centre (the axle midpoint, at the
    # wheel radius above the floor)
    carry_z = w.carry_height - r.wheel_radius
    caster_z = -r.wheel_radius + CASTER_RADIUS + CASTER_GAP
    tr = max(1e-6, bar_mass * w.load_length ** 2 / 12.0)
    load = f"""
      <body name="load" pos="0 0 {carry_z!r}">
        <joint name="load_ball" type="ball" damping="0.001"/>
        <inertial pos="{0.5 * w.load_length!r} 0 0" mass="{bar_mass!r}"
                  diaginertia="1e-6 {tr!r} {tr!r}"/>
        <geom name="load_bar" type="capsule" size="0.015"
              fromto="0 0 0 {w.load_length!r} 0 0" mass="0" contype="2"
              conaffinity="1" friction="0.3 0.005 0.0001" priority="1"
              rgba="0.3 0.7 0.3 1"/>
        <body name="load_end" pos="0 0 0">
          <joint name="load_slide" type="slide" axis="1 0 0"
                 range="{c.d_min!r} {c.d_max!r}" limited="true"
                 damping="{w.slide_damping!r}" solreflimit="0.01 1"/>
          <inertial pos="0 0 0" mass="{end_mass!r}"
                    diaginertia="1e-6 1e-6 1e-6"/>
          <site name="load_end_site" pos="0 0 0" size="0.01"/>
        </body>
      </body>"""

    def robot(name: str, rgba: str, extra: str = "") -> str:
        wheels = "".join(f"""
      <body name="{name}_{side}_wheel" pos="0 {y!r} 0">
        <joint name="{name}_{side}_wheel_joint" type="hinge" axis="0 1 0"
               armature="{r.wheel_inertia!r}"
               damping="{r.viscous_friction!r}"/>
        <inertial pos="0 0 0" mass="{WHEEL_MASS!r}"
                  diaginertia="1e-7 1e-7 1e-7"/>
        <geom type="sphere" size="{r.wheel_radius!r}" priority="1"
              friction="{w.wheel_friction!r} 0 0" condim="3" contype="1"
              conaffinity="1" mass="0" group="3"/>
        <geom type="cylinder" size="{r.wheel_radius!r} 0.01"
              zaxis="0 1 0" contype="0" conaffinity="0" mass="0"
              rgba="0.15 0.15 0.15 1"/>
      </body>""" for side, y in (("left", r.half_track),
                                  ("right", -r.half_track)))
        casters = "".join(f"""
      <geom name="{name}_caster_{i}" type="sphere" size="{CASTER_RADIUS!r}"
            pos="{x!r} 0 {caster_z!r}" condim="1" friction="0 0 0" priority="1"
            contype="1" conaffinity="1" mass="0" rgba="0.5 0.5 0.5 1"/>"""
                          for i, x in enumerate((CASTER_OFFSET,
                                                 -CASTER_OFFSET)))
        return f"""
    <body name="{name}" pos="0 0 {r.wheel_radius!r}">
      <freejoint name="{name}_free"/>
      <inertial pos="0 0 {COM_HEIGHT - r.wheel_radius!r}"
                mass="{chassis_mass!r}"
                diaginertia="{i_roll!r} {i_pitch!r} {i_yaw!r}"/>
      <geom type="box" size="0.15 0.08 0.03" pos="0 0 0.01" mass="0"
            contype="0" conaffinity="0" rgba="{rgba}"/>{casters}{wheels}
      <site name="{name}_carry" pos="0 0 {carry_z!r}" size="0.01"/>{extra}
    </body>"""

    return f"""<mujoco model="carry_world">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{w.timestep!r}" integrator="implicitfast"
          cone="elliptic"/>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".82 .82 .8"
             rgb2=".7 .7 .68" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="100 100"/>
  </asset>
  <worldbody>
    <light directional="true" pos="0 0 4" dir="0.3 0.3 -1"/>
    <geom name="floor" type="plane" size="50 50 0.1" condim="3"
          friction="1 0.005 0.0001" contype="1" conaffinity="1"
          material="grid"/>{
    robot("leader", "0.2 0.4 0.9 1", load if w.load else "")}{
    robot("follower", "0.9 0.4 0.2 1")}
  </worldbody>
{_LOAD_LINKS if w.load else ""}
  <actuator>
    <motor name="leader_right" joint="leader_right_wheel_joint"/>
    <motor name="leader_left" joint="leader_left_wheel_joint"/>
    <motor name="follower_right" joint="follower_right_wheel_joint"/>
    <motor name="follower_left" joint="follower_left_wheel_joint"/>
  </actuator>
</mujoco>
"""


_LOAD_LINKS = """
  <contact>
    <exclude body1="leader" body2="load"/>
  </contact>
  <equality>
    <connect name="load_at_follower" site1="load_end_site"
             site2="follower_carry"/>
  </equality>"""


def yaw_of(quat) -> float:
    """Yaw of a MuJoCo quaternion ``[w, x, y, z]``."""
    qw, qx, qy, qz = (float(v) for v in quat)
    return math.atan2(2.0 * (qw * qz + qx * qy),
                      1.0 - 2.0 * (qy * qy + qz * qz))


@dataclass
class LoadState:
    """The load at one instant."""

    travel: float       # slide position: carry point to carry point [m]
    force: float        # force at the slide's end of travel [N] (>= 0)
    at_end: bool        # the slide is against an end of its travel
    attached: bool      # the follower's end is held


class CarryWorld:
    """Step both robots and the load; read their states.

    ``advance(cmd, torque, duration)``: the leader executes ``cmd = (v,
    omega)`` and the follower's wheels take ``torque = [u_r, u_l]`` (right
    first, as the controller sends them; ``None``: no torque command, the
    brakes hold) for ``duration`` seconds, in physics steps no longer than
    ``world.timestep``.  The largest slide force and wheel slip and the
    drops are kept over every physics step.
    """

    def __init__(self, cfg: Config, leader_start, follower_start):
        self.cfg = cfg
        self.robot = cfg.robot
        self.params = cfg.world
        self.model = mujoco.MjModel.from_xml_string(world_xml(cfg))
        self.data = mujoco.MjData(self.model)
        m = self.model
        name = mujoco.mj_name2id
        J, B, E = (mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY,
                   mujoco.mjtObj.mjOBJ_EQUALITY)
        self._body = {k: name(m, B, k) for k in ROBOTS}
        self._free_q = {k: int(m.jnt_qposadr[name(m, J, f"{k}_free")])
                        for k in ROBOTS}
        self._free_v = {k: int(m.jnt_dofadr[name(m, J, f"{k}_free")])
                        for k in ROBOTS}
        sides = ("right", "left")
        self._wheel_q = {k: [int(m.jnt_qposadr[name(
            m, J, f"{k}_{s}_wheel_joint")]) for s in sides] for k in ROBOTS}
        self._wheel_v = {k: [int(m.jnt_dofadr[name(
            m, J, f"{k}_{s}_wheel_joint")]) for s in sides] for k in ROBOTS}
        self._wheel_body = [(k, name(m, B, f"{k}_{s}_wheel"))
                            for k in ROBOTS for s in sides]
        self.has_load = cfg.world.load
        if self.has_load:
            self._slide = name(m, J, "load_slide")
            self._slide_q = int(m.jnt_qposadr[self._slide])
            self._slide_v = int(m.jnt_dofadr[self._slide])
            self._ball_q = int(m.jnt_qposadr[name(m, J, "load_ball")])
            self._eq_follower = name(m, E, "load_at_follower")
            self._load_body = name(m, B, "load")
            self._travel = (cfg.controller.d_min, cfg.controller.d_max)
        self._limit_type = int(mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT)
        r = self.robot
        self._m_lin = r.mass * r.wheel_radius ** 2 + 2.0 * r.wheel_inertia
        self._m_rot = (r.yaw_inertia * r.wheel_radius ** 2
                       + 2.0 * r.wheel_inertia * r.half_track ** 2)
        self.leader_ref = LeaderModel.at(cfg.leader, leader_start)
        self.t = 0.0
        self.drops = 0
        self.drop_times: list[float] = []
        self.force = 0.0
        self.force_max = 0.0
        #: the largest wheel slip of each robot [m/s]
        self.slip_max = {k: 0.0 for k in ROBOTS}
        self.end_steps = 0
        self.steps = 0
        #: the wheel torques applied in the last step, [u_r, u_l]
        self.applied = {k: np.zeros(2) for k in ROBOTS}
        self.braked = False
        self._vel6 = np.zeros(6)
        self._place(leader_start, follower_start)

    def _place(self, leader_start, follower_start) -> None:
        d, m = self.data, self.model
        for k, (x, y, th) in (("leader", leader_start),
                              ("follower", follower_start)):
            q = self._free_q[k]
            d.qpos[q:q + 3] = (x, y, self.robot.wheel_radius)
            d.qpos[q + 3:q + 7] = (math.cos(0.5 * th), 0.0, 0.0,
                                   math.sin(0.5 * th))
        if not self.has_load:
            mujoco.mj_forward(m, d)
            return
        lx, ly, lth = leader_start
        fx, fy, _ = follower_start
        # the load's x axis from the leader's carry point to the
        # follower's, relative to the leader's heading
        rel = math.atan2(fy - ly, fx - lx) - lth
        b = self._ball_q
        d.qpos[b:b + 4] = (math.cos(0.5 * rel), 0.0, 0.0, math.sin(0.5 * rel))
        d.qpos[self._slide_q] = math.hypot(fx - lx, fy - ly)
        mujoco.mj_forward(m, d)

    # -- stepping -------------------------------------------------------------
    def advance(self, cmd, torque, duration: float) -> None:
        """Run ``duration`` seconds; see the class."""
        if duration <= 0.0:
            return
        n = max(1, int(math.ceil(duration / self.params.timestep - 1e-9)))
        h = duration / n
        self.model.opt.timestep = h
        follower_u = self._follower_torque(torque)
        for _ in range(n):
            self._step(cmd, follower_u, h)
        self._slip()

    def _follower_torque(self, torque):
        if torque is None:
            return None
        r = self.robot
        u = np.clip(np.asarray(torque, float), r.torque_min, r.torque_max)
        if not np.all(np.isfinite(u)):
            return None
        return u

    def _wheel_rates(self, k: str) -> tuple[float, float]:
        qv = self.data.qvel
        a, b = self._wheel_v[k]
        return float(qv[a]), float(qv[b])

    def _leader_torque(self, cmd, h: float) -> np.ndarray:
        """The leader's speed servo toward the twist its model executes."""
        ref = self.leader_ref
        v0, w0 = float(ref.twist[0]), float(ref.twist[1])
        ref.advance(cmd, h, 1)
        v1, w1 = float(ref.twist[0]), float(ref.twist[1])
        r, p = self.robot, self.params
        acc, alpha = (v1 - v0) / h, (w1 - w0) / h
        c, l, rad = r.viscous_friction, r.half_track, r.wheel_radius
        s = (self._m_lin * acc + 2.0 * c * v1) / rad
        dd = (self._m_rot * alpha + 2.0 * c * l * l * w1) / (rad * l)
        ff = (0.5 * (s + dd), 0.5 * (s - dd))
        want = ((v1 + l * w1) / rad, (v1 - l * w1) / rad)
        got = self._wheel_rates("leader")
        lim = p.leader_torque_max
        return np.array([max(-lim, min(lim, ff[i] + p.leader_gain
                                       * (want[i] - got[i])))
                         for i in range(2)])

    def _brake_torque(self) -> np.ndarray:
        p = self.params
        if not p.brakes:
            return np.zeros(2)
        lim = p.brake_torque
        return np.array([max(-lim, min(lim, -p.brake_gain * x))
                         for x in self._wheel_rates("follower")])

    def _step(self, cmd, follower_u, h: float) -> None:
        d, m = self.data, self.model
        lu = self._leader_torque(cmd, h)
        fu = self._brake_torque() if follower_u is None else follower_u
        self.braked = follower_u is None
        self.applied["leader"], self.applied["follower"] = lu, fu
        d.ctrl[0], d.ctrl[1] = lu[0], lu[1]
        d.ctrl[2], d.ctrl[3] = fu[0], fu[1]
        mujoco.mj_step(m, d)
        self.t += h
        self.steps += 1
        self._after_step()

    def _after_step(self) -> None:
        if self.has_load:
            self._load_force()

    def _load_force(self) -> None:
        d = self.data
        force = 0.0
        travel = d.qpos[self._slide_q]
        if not self._travel[0] < travel < self._travel[1]:
            # at an end of travel: the limit's constraint force
            rows = (d.efc_type == self._limit_type) & (d.efc_id == self._slide)
            if rows.any():
                force = float(np.max(np.abs(d.efc_force[rows])))
        self.force = force
        if force > END_FORCE_EPS:
            self.end_steps += 1
        self.force_max = max(self.force_max, force)
        if force > self.params.breakaway_force and self.attached:
            d.eq_active[self._eq_follower] = 0
            self.drops += 1
            self.drop_times.append(self.t)

    def _slip(self) -> None:
        """Wheel slip: the speed of each wheel's contact point (its lowest
        point) over the floor, 0 when it rolls; taken at the end of each
        :meth:`advance`."""
        d, m = self.data, self.model
        rad = self.robot.wheel_radius
        v6 = self._vel6
        for k, b in self._wheel_body:
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, b, v6, 0)
            # v_contact = v_centre + omega x (0, 0, -r)
            slip = math.hypot(v6[3] - rad * v6[1], v6[4] + rad * v6[0])
            if slip > self.slip_max[k]:
                self.slip_max[k] = slip

    # -- states ---------------------------------------------------------------
    @property
    def attached(self) -> bool:
        """The follower's end of the load is held (always, with no load)."""
        if not self.has_load:
            return True
        return bool(self.data.eq_active[self._eq_follower])

    def pose(self, k: str) -> np.ndarray:
        """``[x, y, yaw]`` of robot ``k``'s rotation centre."""
        q = self._free_q[k]
        qp = self.data.qpos
        return np.array([float(qp[q]), float(qp[q + 1]),
                         yaw_of(qp[q + 3:q + 7])])

    def twist(self, k: str) -> np.ndarray:
        """``[v, omega]``: forward speed and yaw rate of robot ``k``."""
        d = self.data
        v = self._free_v[k]
        yaw = yaw_of(d.qpos[self._free_q[k] + 3:self._free_q[k] + 7])
        fwd = (float(d.qvel[v]) * math.cos(yaw)
               + float(d.qvel[v + 1]) * math.sin(yaw))
        # the free joint's angular velocity is in the body frame
        rot = d.xmat[self._body[k]].reshape(3, 3)
        omega = float(rot[2] @ d.qvel[v + 3:v + 6])
        return np.array([fwd, omega])

    def state(self, k: str) -> np.ndarray:
        """``[x, y, yaw, v, omega]`` of robot ``k``."""
        return np.concatenate([self.pose(k), self.twist(k)])

    def wheels(self, k: str) -> tuple[np.ndarray, np.ndarray]:
        """Wheel angles and rates ``(right, left)`` of robot ``k``."""
        qp, qv = self.data.qpos, self.data.qvel
        return (np.array([float(qp[i]) for i in self._wheel_q[k]]),
                np.array([float(qv[i]) for i in self._wheel_v[k]]))

    def load(self) -> LoadState | None:
        if not self.has_load:
            return None
        return LoadState(travel=float(self.data.qpos[self._slide_q]),
                         force=self.force, at_end=self.force > END_FORCE_EPS,
                         attached=self.attached)

    def slide_rate(self) -> float:
        """The slide's travel rate [m/s] (0 with no load)."""
        if not self.has_load:
            return 0.0
        return float(self.data.qvel[self._slide_v])

    def load_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Position of the load's leader end and its quaternion
        ``[w, x, y, z]``, in the world frame."""
        b = self._load_body
        return (np.array(self.data.xpos[b], float),
                np.array(self.data.xquat[b], float))

    def stats(self) -> dict:
        """What the load and the wheels went through so far."""
        return {"load_dropped": int(self.drops),
                "load_force_max": float(self.force_max),
                "wheel_slip_max": float(self.slip_max["follower"]),
                "leader_wheel_slip_max": float(self.slip_max["leader"]),
                "load_end_steps": int(self.end_steps),
                "load_drop_times_s": [float(t) for t in self.drop_times]}


class WorldPlant:
    """:class:`CarryWorld` behind the interface of the core simulator's
    worlds (``carry_follower.simulation.sim.OwnPlant``): ``advance(cmd,
    torque, h)``, then ``leader_pose``, ``leader_twist`` and ``follower``
    (``[x, y, theta, v, omega]``), read once per sub-step.

    ``keep_states``: keep ``(t, qpos)`` of every sub-step in
    :attr:`history` (to draw or render the run afterwards)."""

    def __init__(self, cfg: Config, leader_start, follower_start,
                 keep_states: bool = False):
        self.world = CarryWorld(cfg, leader_start, follower_start)
        self.history: list | None = [] if keep_states else None
        self._read()

    def _read(self) -> None:
        w = self.world
        self.leader_pose = w.pose("leader")
        self.leader_twist = w.twist("leader")
        self.follower = w.state("follower")
        if self.history is not None:
            self.history.append((w.t, w.data.qpos.copy()))

    def advance(self, cmd, torque, h: float) -> None:
        self.world.advance(cmd, torque, h)
        self._read()

    def load(self) -> LoadState | None:
        return self.world.load()

    def stats(self) -> dict:
        return self.world.stats()
