<?xml version="1.0" encoding="UTF-8" ?>
<!-- lc2's default Fast DDS participant profile (lc2_ros.middleware): the built-in transports
     (shared memory + UDPv4), with a 32 MiB shared-memory segment and messages up to 8 MiB.
     Fast DDS's default 512 KiB segment cannot carry a 64 x 1024 scan (~0.5-1 MB), which
     then goes fragmented over UDP: the demo's scan -> descriptor latency between processes
     was p50 630 ms with the default and 50 ms with this profile. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_big</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
      <maxMessageSize>8388608</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="lc2_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_big</transport_id>
        <transport_id>udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
