"""Active localization of static targets with a mobile stereo camera, for ROS 2."""

__version__ = '0.1.0'
