# 100 Hz torque control with a 0.5 s look-ahead: the default
# (config/carry_follower.yaml) since it replaced the 20 Hz follower; this
# overlay restates its rate settings, so that scripts that name it keep
# working and a 20 Hz base file (config/20hz.yaml) can be brought back up:
#   --params-file config/carry_follower.yaml --params-file config/100hz.yaml
# The QP's size stays that of a 20 Hz problem: the first sample's torques
# free, the rest of the horizon in 9 held blocks (move_blocks), and the
# band's rows 20 ms apart on a 10 ms prediction grid (band_points 1,
# band_spacing).  Every time constant is in seconds (leader_ramp_s,
# gain_period for band_decay and observer_gain), so the same values mean the
# same thing at 20 Hz and at 100 Hz (docs/rate.md).
/**:
  ros__parameters:
    controller:
      ts: 0.01                # s
      horizon: 50             # steps: 0.5 s, as 10 steps at 20 Hz
      move_blocks: 10         # torque blocks: 1 sample, then 9 of 5-6
      band_points: 1          # prediction instants per T_s (10 ms)
      band_spacing: 0.02      # s between constrained instants
      q_omega: 2.0            # omega tracking weight: 10 x T_s / 50 ms.  At
                              # 10 the omega loop chatters at 100 Hz and a
                              # follower driving backwards falls behind
                              # (17 of 200 random drives out of the tight
                              # band; 0 of 40 with 2.0: docs/rate.md)
    sim:
      substeps: 2             # 5 ms sub-steps, as at 20 Hz: D is sampled
                              # and the states are published at 200 Hz at
                              # either rate
