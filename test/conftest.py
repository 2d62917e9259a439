import os

# Every rclpy process the tests start (in-process or children) keeps DDS discovery on loopback and
# uses a domain of its own, so parallel runs and other machines' traffic never mix with ours.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
