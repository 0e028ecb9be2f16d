# Every state fault of the robustness table at once (the 'all' cases
# without the plant mismatch): 10 % of each odometry stream and of the
# torques lost, both odometries 50 ms late with 5 mm / 0.01 rad noise, the
# leader's at 20 Hz out of phase with the control instants.
#   python -m carry_follower.sim --faults config/faults/all_state_faults.yaml
#   run_scenario --mode lockstep|realtime --faults config/faults/all_state_faults.yaml
seed: 1
leader_odom:
  rate: 20.0
  rate_offset: 0.025
  drop: 0.1
  delay: 0.05
  pose_noise: 0.005
  yaw_noise: 0.01
follower_odom:
  drop: 0.1
  delay: 0.05
  pose_noise: 0.005
  yaw_noise: 0.01
wheel_torques:
  drop: 0.1
