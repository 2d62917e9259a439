<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS participant profile for large images (shipped with stereowide_ros).

     With Fast DDS defaults, KITTI-size images published best-effort to another process are mostly
     lost (the default shared-memory segment is 0.5 MB; a 1.4 MB bgr8 frame or a 1.9 MB 32FC1
     disparity does not fit and falls back to fragmented UDP).  A 32 MB segment and larger socket
     buffers fix that.  It matters on the *publishing* side: the stereowide node applies it to its own
     participant unless FASTRTPS_DEFAULT_PROFILES_FILE is already set; camera drivers can use it with
       export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix stereowide_ros)/share/stereowide_ros/config/fastdds_large_images.xml
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>stereowide_shm</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>stereowide_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>8388608</sendBufferSize>
      <receiveBufferSize>8388608</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="stereowide_large_images" is_default_profile="true">
    <rtps>
      <sendSocketBufferSize>8388608</sendSocketBufferSize>
      <listenSocketBufferSize>8388608</listenSocketBufferSize>
      <userTransports>
        <transport_id>stereowide_shm</transport_id>
        <transport_id>stereowide_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
