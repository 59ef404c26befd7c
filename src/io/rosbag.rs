//! ROS 2 bags (being written).
