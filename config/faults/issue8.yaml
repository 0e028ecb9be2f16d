# The issue's measurement: 10 % of the leader odometry dropped, the rest
# 50 ms late, 5 mm Gaussian noise on its position.
seed: 1
leader_odom:
  drop: 0.1
  delay: 0.05
  pose_noise: 0.005
