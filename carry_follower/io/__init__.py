"""Files and pictures (ROS-free): MCAP bags (writing, reading, the ROS 2
profile), marker geometry and the Foxglove layout."""
