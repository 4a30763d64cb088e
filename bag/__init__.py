"""Recording, reading and replaying ROS 2 MCAP logs shaped the way rosbag2 writes them."""
