# The leader's odometry degraded as in leader_drop_delay_noise.yaml (10 %
# dropped, the rest 50 ms late, 5 mm noise) and its command, heard as
# intent, 50 ms late as well: the command no earlier than the odometry.
#   python -m carry_follower.sim --faults config/faults/leader_drop_delay_noise_cmd_late.yaml
#   run_scenario --mode lockstep|realtime --faults config/faults/leader_drop_delay_noise_cmd_late.yaml
seed: 1
leader_odom:
  drop: 0.1
  delay: 0.05
  pose_noise: 0.005
leader_cmd:
  delay: 0.05
