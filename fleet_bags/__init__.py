"""rosbag2 bags of a fleet's topics (MCAP storage) through the rosbags library: no ROS needed."""

from .bags import BagError, BagWriter, bag_info, raw_messages, read_messages, read_run, typestore

__all__ = ["BagError", "BagWriter", "bag_info", "raw_messages", "read_messages", "read_run", "typestore"]
