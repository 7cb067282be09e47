#!/bin/sh
# Turn `pip freeze` into requirements.lock: drop the metadata-only names that the ros-jazzy-*
# wheels embed (rclpy, std_msgs, rmw_dds_common, rosidl_* ...: snake_case, not installable
# on their own), and pin torch without its local label so pip takes the CPU build on disk.
echo "# Exact pins for ccisac (Python 3.11). ROS 2 Jazzy comes from the ros-jazzy-* wheels on PyPI."
echo "# torch==2.13.0 is the CPU build that lies on this disk; an unpinned torch pulls a multi-GB CUDA build."
echo "# Regenerate: make lock (from the working .venv)."
awk -F'==' '
  $1 == "typing_extensions" { print; next }
  $1 ~ /^[a-z0-9]+(_[a-z0-9]+)+$/ || $1 == "rclpy" || $1 == "rcutils" { next }
  { sub(/\+cpu$/, ""); print }'
