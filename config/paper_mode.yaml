# The paper's method exactly (Nakamura & Kawabe, eqs. 11-24), on top of
# config/carry_follower.yaml:
#   --params-file config/carry_follower.yaml --params-file config/paper_mode.yaml
# `make reproduce` and the golden regression test use these settings
# (carry_follower.params.paper_faithful_overrides holds the same keys).
/**:
  ros__parameters:
    controller:
      constraint_mode: paper
      reference_mode: paper
      disturbance_observer: false
      solver: osqp
      qp_form: condensed
      move_blocks: 0          # one torque pair per sample, as eq. 23
      hedge_speed: 0.0        # D^d as given, the band as given
      ts: 0.05                # the paper's rate and horizon as this
      horizon: 10             # package chose them (docs/paper.md), not
      q_omega: 10.0           # the 100 Hz default's
      leader_intent: false    # the paper's follower hears no command
      band_points: 2
      band_spacing: 0.0
    sim:
      substeps: 10            # 5 ms sub-steps at T_s 0.05
