"""The ROS side: the rclpy node (node.py), its health on /diagnostics (diagnostics.py), the ROS
environment of our processes (ros_env.py) and the node as a child process with a DDS client
(node_process.py).

May import: ``model``, ``camera``, ``data``, ``pipeline``, ``evaluation``; not ``bag``."""
