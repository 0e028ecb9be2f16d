"""What no controller can do: the distance a leader's step change forces.

The controller samples every ``T_s``; a leader command that changes at a
sample instant shows in the leader's odometry at the next one, so the
follower learns of it one period late, and then its acceleration is bounded
by its motors (eq. 5 with both wheels at the torque limit).  Along the line
between the robots, if the leader's speed component steps from ``v0`` to
``v1`` (at the leader model's acceleration limit) while the follower matched
``v0``, the distance changes by at least

    e = int_0^{t*} (v_l(t) - v_f(t)) dt,

where the follower keeps ``v0`` for ``T_s`` and then accelerates as hard as
it can towards ``v1``, and ``t*`` is when its speed has caught up with the
leader's (after that the gap stops growing).  No causal controller does
better: any follower speed closer to ``v1`` before ``T_s`` would need
knowledge it does not have, and after ``T_s`` none accelerates faster.  A
follower held at ``D^d`` therefore leaves the band when ``|e|`` exceeds the
distance from ``D^d`` to the edge it moves towards.
"""

from __future__ import annotations

import math

import numpy as np

from ..control.model import DiffDriveModel
from ..params import LeaderParams, RobotParams


def radial_step_excursion(robot: RobotParams, leader: LeaderParams,
                          ts: float, v0: float, v1: float,
                          dt: float = 1e-5, along: float = 1.0,
                          delay: float = 0.0,
                          command_known: bool = False) -> float:
    """The least change of D (m, signed: negative = the gap closes) when the
    leader's speed along the line steps ``v0 -> v1`` and the follower,
    matched at ``v0``, reacts one sample later at full torque.  ``along``
    (0..1] is |cos| of the angle between the leader's heading and the line:
    its speed along the line ramps at ``along * accel_max``.

    ``delay``: the leader's state reaches the follower this much later
    (input delay), so it reacts ``ts + delay`` after the step.
    ``command_known``: the follower hears the leader's *command* when the
    leader does (the command as intent, subject to ``delay`` but not to
    the sample of the leader's odometry): it reacts at the first control
    instant after ``delay``, a sample at worst and on average half of one;
    this bound takes the worst."""
    if not (math.isfinite(ts) and ts > 0.0):
        raise ValueError(f"ts = {ts!r}: must be a finite number > 0")
    if not (math.isfinite(delay) and delay >= 0.0):
        raise ValueError(f"delay = {delay!r}: must be a finite number >= 0")
    react = (math.ceil(delay / ts - 1e-9) * ts if command_known
             else ts + delay)
    m = DiffDriveModel.from_params(robot)
    ramp = leader.accel_max * max(abs(along), 1e-6)
    sigma = 2.0 * (robot.torque_max if v1 > v0 else robot.torque_min)
    sgn = 1.0 if v1 > v0 else -1.0
    t, vl, vf, gap = 0.0, v0, v0, 0.0
    if v1 == v0:
        return 0.0
    while True:
        vl = v0 + sgn * min(ramp * t, abs(v1 - v0))
        if t >= react:
            vf += dt * (m.a1 * vf + m.b1 * sigma)
        gap += dt * (vl - vf)
        t += dt
        if t > react and sgn * (vf - vl) >= 0.0 and abs(vl - v1) < 1e-12:
            return gap
        if t > 10.0:
            return math.copysign(math.inf, gap)


def forced_excursions(trace, robot: RobotParams, leader: LeaderParams,
                      profile, d_des: float) -> list[tuple[float, float]]:
    """``(t, e)`` for every change of the leader's command in ``profile``:
    ``e`` the least change of D it forces (:func:`radial_step_excursion`),
    with the line between the robots as it was in ``trace`` at that
    instant and the follower assumed at ``D^d`` on it."""
    ts = trace.ts
    t = np.asarray(trace.t)
    lp = np.asarray(trace.leader_pose)
    fp = np.asarray(trace.follower_pose)
    out = []
    for i in range(1, len(profile.t) + 1):
        tc = profile.t[i] if i < len(profile.t) else profile.end
        v_old = profile.v[i - 1]
        v_new = profile.v[i] if i < len(profile.t) else 0.0
        if v_new == v_old:
            continue
        k = int(np.searchsorted(t, tc - 1e-9))
        if k >= len(t):
            continue
        u = lp[k, :2] - fp[k, :2]
        n = math.hypot(*u)
        if n < 1e-9:
            continue
        c = float(np.dot(u / n, [math.cos(lp[k, 2]), math.sin(lp[k, 2])]))
        e = radial_step_excursion(robot, leader, ts, v_old * c, v_new * c,
                                  along=c, dt=1e-4)
        out.append((float(tc), e))
    return out


def forced_out_of_band(excursions, d_des: float, d_min: float,
                       d_max: float) -> bool:
    """Whether any forced excursion from ``D^d`` crosses an edge."""
    return any(d_des + e < d_min or d_des + e > d_max
               for _, e in excursions)


#: The leader steps the table of :func:`main` reports (m/s along the line).
STEPS = (("reversal", 0.5, -0.5), ("stop", 0.5, 0.0), ("start", 0.0, 0.5),
         ("half reversal", 0.5, -0.25))


def main(argv=None) -> int:
    """Print the least change of D each leader step forces, per sample
    time, input delay and whether the leader's command is known."""
    import argparse
    import sys

    from ..params import ParameterError, load_config
    ap = argparse.ArgumentParser(
        prog="python -m carry_follower.feasibility",
        description="What no follower can do: the least change of D a "
                    "leader step forces (the follower at D^d, matched to "
                    "the leader, reacting at full torque).")
    ap.add_argument("--ts", type=float, nargs="+",
                    default=[0.05, 0.02, 0.01], help="sample times [s]")
    ap.add_argument("--delay", type=float, nargs="+", default=[0.0, 0.05],
                    help="input delays of the leader's state [s]")
    ap.add_argument("--params-file", metavar="YAML",
                    help="robot and leader parameters (default: shipped)")
    args = ap.parse_args(argv)
    for x in args.ts + args.delay:
        if not math.isfinite(x) or x < 0.0:
            ap.error(f"{x!r}: sample times and delays must be finite, >= 0")
    if any(t <= 0.0 for t in args.ts):
        ap.error("sample times must be > 0")
    try:
        cfg = load_config(args.params_file)
    except (ParameterError, OSError) as exc:
        ap.error(str(exc))
    print("least change of D [mm] a leader step forces (negative: the gap "
          "closes)")
    head = f"{'T_s [s]':>8s} {'delay [s]':>9s} {'command':>8s}" + "".join(
        f" {name + f' {a:+.2f}->{b:+.2f}':>24s}" for name, a, b in STEPS)
    print(head)
    for ts in args.ts:
        for delay in args.delay:
            for known in (False, True):
                cells = [1e3 * radial_step_excursion(
                    cfg.robot, cfg.leader, ts, a, b, dt=1e-5, delay=delay,
                    command_known=known) for _, a, b in STEPS]
                print(f"{ts:8.3f} {delay:9.3f} {'known' if known else '-':>8s}"
                      + "".join(f" {c:24.1f}" for c in cells))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
