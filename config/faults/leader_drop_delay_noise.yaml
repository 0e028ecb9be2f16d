# The leader's odometry degraded alone: 10 % of it dropped, the rest 50 ms
# late, with 5 mm Gaussian noise on its position.
#   python -m carry_follower.sim --faults config/faults/leader_drop_delay_noise.yaml
#   run_scenario --mode lockstep|realtime --faults config/faults/leader_drop_delay_noise.yaml
seed: 1
leader_odom:
  drop: 0.1
  delay: 0.05
  pose_noise: 0.005
