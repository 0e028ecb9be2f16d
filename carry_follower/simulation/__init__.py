"""The core simulator (ROS-free): the closed loop of leader, follower plant
and controller on one clock, the scenario definitions and the fault
injection."""
