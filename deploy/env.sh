# Sourced by the deploy and test scripts: the ROS 2 environment that keeps discovery on this machine.
# ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST stops Jazzy's default multicast from leaving the host; a random
# ROS_DOMAIN_ID (0-101, see shared ROS2 notes) keeps concurrent runs on one machine apart.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( RANDOM % 100 + 1 ))}"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}"
# Shared-memory segments large enough for camera frames (see deploy/fastdds.xml).
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/fastdds.xml}"
