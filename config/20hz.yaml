# The 20 Hz follower without the leader's command, the package's default
# until 100 Hz with intent replaced it, on top of config/carry_follower.yaml:
#   --params-file config/carry_follower.yaml --params-file config/20hz.yaml
# (the core tools take the overlay alone: python -m carry_follower.sim
# --params-file config/20hz.yaml).  A fifth of the default's control steps:
# the plumbing tests run it; docs/rate.md compares it with the default.
/**:
  ros__parameters:
    controller:
      ts: 0.05                # s
      horizon: 10             # steps: 0.5 s
      q_omega: 10.0
      band_points: 2          # prediction instants per T_s (25 ms)
      band_spacing: 0.0       # every one constrained
      leader_intent: false    # the leader's measured twist, ramped
    sim:
      substeps: 10            # 5 ms sub-steps, as at 100 Hz
