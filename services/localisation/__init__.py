"""The localisation bridge: a real motion-capture system or a ROS 2 pose topic as the fleet's frames."""
