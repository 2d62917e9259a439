"""The camera side without a node: sensor_msgs Image / CompressedImage <-> numpy (image_msgs.py,
compressed.py), rectification from CameraInfo (rectify.py), calibration health (calib_health.py)
and left/right pairing by stamp (sync.py).

May import: ``model``.  ROS message types are used; rclpy is not."""
