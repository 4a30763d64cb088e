<?xml version="1.0" encoding="UTF-8" ?>
<!--
  precontrol's Fast DDS profile (FASTRTPS_DEFAULT_PROFILES_FILE; deploy/env.sh and the supervisor set it).

  Fast DDS's built-in shared-memory transport has 0.5 MB segments. A larger sample, such as a 640x480 rgb8
  camera frame (0.9 MB), then goes over UDP loopback in fragments instead, and a best-effort subscriber
  (SensorData QoS) loses 40% of a 30 Hz camera's frames on this machine. A second shared-memory transport
  with 8 MB segments (a 1920x1080 rgb8 frame is 6.2 MB) carries them: no loss measured. The segment is the
  publisher's, so a camera driver on the same host needs this profile too.

  The built-in transports stay (useBuiltinTransports), so discovery and the network are as ROS configures
  them: ROS_AUTOMATIC_DISCOVERY_RANGE and ROS_STATIC_PEERS apply unchanged.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>shm_large_samples</transport_id>
        <type>SHM</type>
        <segment_size>8388608</segment_size>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="precontrol" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>shm_large_samples</transport_id>
        </userTransports>
        <useBuiltinTransports>true</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
