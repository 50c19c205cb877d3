<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of the bridge's participant (rmw_fastrtps_cpp; other middlewares ignore it).

     Fast DDS's default transports (shared memory and UDPv4), with a shared-memory segment of
     16 MB instead of the default 512 KB. Every sample the bridge sends to a process on this
     machine is copied into its participant's segment until each reader has taken it: a
     640x480 rgb8 image is 900 KB, a stereo frame 1.8 MB, so the default segment does not hold
     one frame. Measured (docs/reliability.md): with it, images and joint states were lost or
     held back for a retransmission, the tracker dropped unpaired images and the learner's
     joint states arrived after the features of the same frame. The bridge loads this file
     only when neither FASTRTPS_DEFAULT_PROFILES_FILE nor FASTDDS_DEFAULT_PROFILES_FILE is
     set (a deployment's own profile wins). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>visuomotor_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>visuomotor_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="visuomotor_bridge" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>visuomotor_shm</transport_id>
        <transport_id>visuomotor_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
