"""The robot body: a real robot through ROS 2 (zenoh-bridge-ros2dds) and MCAP recording / replay."""
