"""hilserve robot_io package."""
