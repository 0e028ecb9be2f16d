"""The control core, ROS-free: the torque-driven model, the reference law,
the band's constraints (paper and predictive modes), the horizon predictor
and input blocking, the QP, the receding-horizon controller, the input
conditioning (staleness, observer, intent), the carry guard's decision and
the status record."""
