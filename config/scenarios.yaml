# Leader drives of the paper's section V, one source for the core simulator,
# the orchestrator and the tests.  Each segment holds (v [m/s], omega
# [rad/s]) for `duration` [s]; the leader starts at rest.  The paper shows
# the paths (figs. 11, 12) but not their dimensions: see README, "Values
# the paper leaves out".
straight:
  description: >-
    Straight path with two corners (fig. 11): v_l = 0.5 on straights; at each
    corner v_l = 0.05 and omega_l = -pi/4 then +pi/4 for 1.5 s (a 67.5 deg
    turn; the corner length is fitted to the paper's wide-band D_max, see
    README).
  leader_start: [1.0, 1.0, 1.5707963267948966]
  follower_start: [1.0, 0.5, 1.5707963267948966]
  segments:
    - {duration: 4.0, v: 0.5, omega: 0.0}
    - {duration: 1.5, v: 0.05, omega: -0.7853981633974483}
    - {duration: 4.0, v: 0.5, omega: 0.0}
    - {duration: 1.5, v: 0.05, omega: 0.7853981633974483}
    - {duration: 4.0, v: 0.5, omega: 0.0}
    - {duration: 1.0, v: 0.0, omega: 0.0}
straight_90:
  description: >-
    The straight path with 90 deg corners (omega_l = -+pi/4 for 2 s): harder
    than the paper's; paper mode leaves the [0.45, 0.55] band here (the
    reference law barely turns the follower in the corner).  A target for
    the improved mode, not one of the paper's four scenarios.
  leader_start: [1.0, 1.0, 1.5707963267948966]
  follower_start: [1.0, 0.5, 1.5707963267948966]
  segments:
    - {duration: 4.0, v: 0.5, omega: 0.0}
    - {duration: 2.0, v: 0.05, omega: -0.7853981633974483}
    - {duration: 4.0, v: 0.5, omega: 0.0}
    - {duration: 2.0, v: 0.05, omega: 0.7853981633974483}
    - {duration: 4.0, v: 0.5, omega: 0.0}
    - {duration: 1.0, v: 0.0, omega: 0.0}
circle:
  description: >-
    Circular path (fig. 12): two semicircles of radius 1 m in opposite
    senses (an S), v_l = 0.5, omega_l = +-0.5 rad/s.
  leader_start: [1.0, 1.0, 1.5707963267948966]
  follower_start: [1.0, 0.5, 1.5707963267948966]
  segments:
    - {duration: 6.283185307179586, v: 0.5, omega: 0.5}
    - {duration: 6.283185307179586, v: 0.5, omega: -0.5}
    - {duration: 1.0, v: 0.0, omega: 0.0}
# ---------------------------------------------------------------------------
# The public hard set: drives within the paper's speeds (|v| <= 0.5 m/s,
# |omega| <= pi/4) or the leader model's limits where a drive says so, each
# chosen to break something the paper's one-step bounds rely on.
# scenarios.HARD_SET lists them; `straight_90` above is the first.
stop:
  description: >-
    A stop from full speed: 0.5 m/s for 4 s, then a stop as hard as the
    leader model allows (10 m/s^2: 0.5 m/s gone in 50 ms), 3 s standing, a
    restart at full acceleration and a second stop.  The follower, 0.5 m
    behind at 0.5 m/s, must brake at once and not close in below D_min.
  leader_start: [1.0, 1.0, 1.5707963267948966]
  follower_start: [1.0, 0.5, 1.5707963267948966]
  segments:
    - {duration: 4.0, v: 0.5, omega: 0.0}
    - {duration: 3.0, v: 0.0, omega: 0.0}
    - {duration: 3.0, v: 0.5, omega: 0.0}
    - {duration: 2.0, v: 0.0, omega: 0.0}
u_turn:
  description: >-
    A tight U-turn that brings the leader back towards the follower: 3 s at
    0.5 m/s, then 180 deg at 0.2 m/s and pi/4 rad/s (radius 0.25 m), then
    straight back at 0.5 m/s, past where the follower is.  Paper mode's
    reference keeps pushing the follower forward (v^d contains +v_l), into
    the leader; the follower has to turn and back away.
  leader_start: [1.0, 1.0, 1.5707963267948966]
  follower_start: [1.0, 0.5, 1.5707963267948966]
  segments:
    - {duration: 3.0, v: 0.5, omega: 0.0}
    - {duration: 4.0, v: 0.2, omega: 0.7853981633974483}
    - {duration: 5.0, v: 0.5, omega: 0.0}
    - {duration: 1.0, v: 0.0, omega: 0.0}
reverse:
  description: >-
    The leader reverses: 3 s forward at 0.5 m/s, 4 s backwards at -0.5 m/s
    (straight into the follower), 3 s forward again.  Each change of
    direction is a 1 m/s step in the leader's velocity within 0.1 s.
  leader_start: [1.0, 1.0, 1.5707963267948966]
  follower_start: [1.0, 0.5, 1.5707963267948966]
  segments:
    - {duration: 3.0, v: 0.5, omega: 0.0}
    - {duration: 4.0, v: -0.5, omega: 0.0}
    - {duration: 3.0, v: 0.5, omega: 0.0}
    - {duration: 1.0, v: 0.0, omega: 0.0}
s_curve:
  description: >-
    An S-curve at the limits of the paper's leader speeds: 0.5 m/s with
    omega switching between +pi/4 and -pi/4 (radius 0.64 m) every 4 s, so
    that the follower, cutting inside one arc, is on the outside of the
    next.
  leader_start: [1.0, 1.0, 1.5707963267948966]
  follower_start: [1.0, 0.5, 1.5707963267948966]
  segments:
    - {duration: 2.0, v: 0.5, omega: 0.7853981633974483}
    - {duration: 4.0, v: 0.5, omega: -0.7853981633974483}
    - {duration: 4.0, v: 0.5, omega: 0.7853981633974483}
    - {duration: 2.0, v: 0.5, omega: -0.7853981633974483}
    - {duration: 1.0, v: 0.0, omega: 0.0}
spin:
  description: >-
    A spin in place at the leader model's top rate (2 rad/s) after a short
    drive, then a drive off in the new direction: the leader's centre does
    not move while it spins, so the follower must not react to its heading,
    and then it must follow a leader that leaves at an angle.
  leader_start: [1.0, 1.0, 1.5707963267948966]
  follower_start: [1.0, 0.5, 1.5707963267948966]
  segments:
    - {duration: 2.0, v: 0.5, omega: 0.0}
    - {duration: 2.356194490192345, v: 0.0, omega: 2.0}
    - {duration: 4.0, v: 0.5, omega: 0.0}
    - {duration: 1.0, v: 0.0, omega: 0.0}
start_full_accel:
  description: >-
    A start from standstill at the leader model's full acceleration
    (10 m/s^2) straight into a turn: after 1 s at rest, 0.5 m/s and pi/4
    rad/s at once for 3 s, then straight.  The follower sees the leader move
    one sample late and must accelerate and turn together.
  leader_start: [1.0, 1.0, 1.5707963267948966]
  follower_start: [1.0, 0.5, 1.5707963267948966]
  segments:
    - {duration: 1.0, v: 0.0, omega: 0.0}
    - {duration: 3.0, v: 0.5, omega: 0.7853981633974483}
    - {duration: 3.0, v: 0.5, omega: 0.0}
    - {duration: 1.0, v: 0.0, omega: 0.0}
