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
