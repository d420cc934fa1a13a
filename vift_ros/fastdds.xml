<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for vift_ros on one machine with camera-size messages (FASTDDS_DEFAULT_PROFILES_FILE=this file).
  - Shared memory with 8 MiB segments: Fast DDS's default segment (512 KiB) is smaller than one KITTI colour image
    (1.4 MB), so such images go over UDP in 64 KiB fragments, and with best-effort QoS (image_qos:=sensor_data, the
    node's default) a sample that loses one fragment is lost whole. Measured here with a plain rclpy subscriber,
    rendered 1241x376 rgb8 at 10 Hz: 193 of 301 images arrived with the default transports, 301 of 301 with this one.
  - UDPv4 beside it, for participants on other hosts.
  - Writers send heartbeats every 0.1 s (default 3 s): a reliable sample lost right after discovery is repaired at
    once instead of seconds later (a lockstep replay otherwise stalls).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>vift_shm</transport_id>
      <type>SHM</type>
      <segment_size>8388608</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>vift_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="vift_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>vift_shm</transport_id>
        <transport_id>vift_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
  <publisher profile_name="vift_publisher" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </publisher>
</profiles>
