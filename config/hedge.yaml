# The follower that hedges against the leader's next command, on top of
# config/carry_follower.yaml (docs/adversary.md, "A follower that hedges"):
#   python -m carry_follower.falsify --params-file config/hedge.yaml ...
# The band the constraint rows enforce is narrowed, every sample, to the
# distances from which a step of the leader's speed to +-0.5 m/s (the
# paper's leader speeds) is absorbable, and D^d moved into it; the heading
# term of the reference aligns the follower with the leader's line of motion.
/**:
  ros__parameters:
    controller:
      hedge_speed: 0.5        # m/s: the paper's leader speeds
      hedge_margin: 0.004     # m
      hedge_target: true
      hedge_rows: true
      ff_phi_axis: true
