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
