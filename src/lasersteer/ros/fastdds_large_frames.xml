<?xml version="1.0" encoding="UTF-8" ?>
<!-- lasersteer's Fast DDS profile for its ROS 2 nodes: camera frames in one shared-memory message.

     With Fast DDS's default transports a 768x576 bgr8 frame (1.3 MB) is larger than the
     shared-memory segment (512 KB) and travels in 64 KB fragments: 15-26 ms from its reception to
     the subscriber's callback on the project's machine, against 5 ms in one message of a larger
     segment (benchmarks/RESULTS.md, ROS 2, 2026-12-22 night). UDPv4 stays for peers on other
     hosts. The nodes use this file only when no Fast DDS profile is set
     (FASTDDS_DEFAULT_PROFILES_FILE / FASTRTPS_DEFAULT_PROFILES_FILE) and the middleware is Fast
     DDS; a camera driver in another process gains the same by loading it too. -->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>lasersteer_shm_large</transport_id>
        <type>SHM</type>
        <!-- Room for a writer's history of full frames; the segment is sparse: only what is
             written takes memory. maxMessageSize holds a 1920x1080 bgr8 frame (6.2 MB). -->
        <segment_size>16777216</segment_size>
        <maxMessageSize>8388608</maxMessageSize>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>lasersteer_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="lasersteer_large_frames" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>lasersteer_shm_large</transport_id>
          <transport_id>lasersteer_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
