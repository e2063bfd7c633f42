#!/usr/bin/env bash
# Installs ROS 2 Jazzy's rclpy with Fast DDS and the message packages the `graspmolmo ros2` tests
# use, from the PyPI wheels, into a venv; prints the venv's path on the last line. Test tooling
# only: graspmolmo itself needs no ROS installation and never runs Python. Idempotent.
#   export GRASPMOLMO_ROS2_PEER="$(bash tests/ros2/setup.sh | tail -n1)"
set -euo pipefail
DIR="${GRASPMOLMO_ROS2_PEER:-$HOME/.cache/graspmolmo/ros2-jazzy-peer}"
if [ ! -f "$DIR/.complete" ]; then
  rm -rf "$DIR"
  mkdir -p "$(dirname "$DIR")"
  python3 -m venv "$DIR"
  "$DIR/bin/python" -m pip install --quiet --disable-pip-version-check \
    "ros-jazzy-rclpy[fastrtps]==7.1.6" ros-jazzy-sensor-msgs==5.3.6 ros-jazzy-geometry-msgs==5.3.6 \
    ros-jazzy-std-msgs==5.3.6 ros-jazzy-visualization-msgs==5.3.6 ros-jazzy-diagnostic-msgs==5.3.6 >&2
  touch "$DIR/.complete"
fi
echo "$DIR"
