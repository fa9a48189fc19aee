"""ROS and MCAP teleoperation recordings: sources (reading), messages (decoding), cameras (detection),
recipe (YAML), converter (sync + episode), inspect (summary and suggested recipe)."""

from converters.ros.converter import RosConverter
from converters.ros.options import RosOptions

__all__ = ["RosConverter", "RosOptions"]
