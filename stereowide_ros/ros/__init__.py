"""The ROS side: the rclpy node (node.py), stereo pair synchronisation (sync.py), its health on
/diagnostics (diagnostics.py), the ROS environment of our processes (ros_env.py) and the node as
a child process with a DDS client (node_process.py)."""
