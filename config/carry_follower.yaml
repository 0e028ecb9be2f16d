# carry_follower parameters, in the ros__parameters layout that
# `--ros-args --params-file` takes.  The core reads the same file
# (carry_follower.params.load_config): one source of truth, and the same
# values as the parameter classes' defaults.  The paper's values where it
# gives them; values it leaves out are marked (*) and explained in the
# README.  The controller ships the improved modes (predictive band,
# feed-forward reference, disturbance observer, DAQP) at 100 Hz with the
# leader's command as intent; config/paper_mode.yaml on top of this file
# gives the paper's method exactly, config/20hz.yaml the earlier 20 Hz
# follower without intent (docs/rate.md).
/**:
  ros__parameters:
    robot:
      mass: 4.0               # (*) kg
      wheel_inertia: 0.005    # I_w, Table I
      yaw_inertia: 0.05       # I_v, Table I
      half_track: 0.1         # l [m], Table I
      viscous_friction: 0.05  # c, Table I
      wheel_radius: 0.05      # r [m], Table I
      torque_min: -1.5        # (*) N m per wheel
      torque_max: 1.5         # (*) N m per wheel
      v_max: 1.0              # (*) m/s
      omega_max: 3.0          # (*) rad/s
    controller:
      ts: 0.01                # (*) s: 100 Hz (docs/rate.md; the paper's method: 0.05)
      horizon: 50             # (*) steps: a 0.5 s look-ahead
      d_des: 0.5              # D^d [m]
      d_min: 0.4              # D_min [m]
      d_max: 0.6              # D_max [m]
      k_rho: 1.5
      k_alpha: 1.5
      k_phi: -0.3
      q_v: 100.0
      q_omega: 2.0            # 10 x T_s / 50 ms: at 10 the omega loop
                              # chatters at 100 Hz (docs/rate.md)
      r_right: 0.1
      r_left: 0.1
      constraint_mode: predictive   # paper | none | predictive
      reference_mode: feedforward   # paper | feedforward
      slack_weight_l1: 1000.0    # see README: 1e4 costs OSQP 3x the iterations
      slack_weight_l2: 100.0
      eps_abs: 1.0e-6
      eps_rel: 1.0e-6
      max_iter: 10000         # OSQP; a re-linearized stop took 4575 once
      polish: true
      solver: daqp            # osqp | daqp (same problem; see README)
      qp_form: auto           # auto | condensed | sparse (osqp only)
      band_points: 1          # prediction instants per T_s
      band_spacing: 0.02      # s between constrained instants (0: every one)
      band_decay: 0.4         # barrier decay gamma per gain_period
      band_geometric_margin: 0.002   # m
      band_iterations: 3      # linearizations per sample at most
      band_relinearize_tol: 0.001    # m
      leader_ramp_s: 0.05     # s: the leader's seen acceleration carried on this long
      leader_intent: true     # predict the leader executing its command (leader/cmd_vel)
      hedge_speed: 0.0        # m/s: target room for a leader step to +-this (0: off; docs/adversary.md)
      hedge_margin: 0.005     # m, beyond the least change of D such a step forces
      hedge_target: true      # move D^d into the hedged band
      hedge_rows: false       # enforce the hedged band in the constraint rows
      ff_cos_min: 0.5
      ff_phi_axis: false      # K_phi aligns with the leader's line of motion (phi mod pi)
      disturbance_observer: true
      observer_gain: 0.5      # per gain_period
      gain_period: 0.05       # s: band_decay and observer_gain are per this period
      move_blocks: 10         # torque blocks over the horizon, at H_p > 10 (0: one per sample):
                              # 1 sample, then 9 of 5-6
    leader:
      v_max: 1.0
      omega_max: 2.0
      accel_max: 10.0
      alpha_max: 20.0
    sim:
      substeps: 2             # 5 ms sub-steps: D sampled, states published at 200 Hz
    inputs:                   # odometry conditioning (README "Faults")
      predict: true           # predict states forward to the control instant
      pose_noise: 0.0         # m, expected x/y noise (0: no filter/margin)
      yaw_noise: 0.0          # rad
      v_noise: 0.0            # m/s
      omega_noise: 0.0        # rad/s
      filter_time: 0.05       # s, filter time constant for noisy inputs
      margin_sigmas: 2.0
      leader_accel: 10.0      # m/s^2 (= leader.accel_max), band margin over a state's age
      max_margin_fraction: 0.15
    guard:                    # the carry guard on the leader's command (docs/carry_guard.md)
      status_timeout: 0.15    # s, controller heartbeat
      state_timeout: 0.1      # s, leader/follower odometry
      fallback_time: 0.25     # s, controller off its QP
      band_margin: 0.02       # m, D outside the band by more than this
      release_time: 0.2       # s, healthy this long before release
      future_tolerance: 0.1   # s
      match_follower: true    # held leader moves with the follower
      match_gain: 1.0         # 1/s
      match_speed_max: 0.5    # m/s
      slowdown: true          # slow down near the band's edges (measured: docs/carry_guard.md)
      slowdown_predicted: true  # act on the predicted D extremes too
      slowdown_zone: 0.015    # m
      slowdown_accel: 2.0     # m/s^2, in the zone
    world:                    # the MuJoCo world (--world mujoco; docs/world.md)
      timestep: 0.001         # s, physics step
      wheel_friction: 1.0     # wheel-floor; a full-torque start slips below ~0.8
      load: true              # the load between the robots
      load_mass: 1.0          # (*) kg, half on each robot
      load_length: 0.7        # m, the bar (its contact with the floor once dropped)
      carry_height: 0.15      # m, ball joints above the floor
      breakaway_force: 40.0   # (*) N at the slide's end: then the load drops
      slide_damping: 0.0      # N s/m inside the travel
      brakes: true            # wheels with no torque command are held
      brake_torque: 3.0       # N m per wheel at most
      brake_gain: 2.0         # N m s/rad
      leader_torque_max: 3.0  # N m per wheel, the leader's speed servo
      leader_gain: 1.0        # N m s/rad, on top of its acceleration feed-forward
