import os

# Every rclpy process the tests start (in-process or children) keeps DDS discovery on loopback and
# uses a domain of its own, so parallel runs and other machines' traffic never mix with ours.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# 20..99: inside the range Fast DDS maps to ports below Linux's ephemeral range
os.environ.setdefault("ROS_DOMAIN_ID", str(20 + os.getpid() % 80))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
