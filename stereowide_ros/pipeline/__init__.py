"""One rectified pair -> the node's outputs, without the node: the parameter table (params.py)
and the typed tool configs' fields with their flags (flags.py), the calibration taken from
CameraInfo and the DisparityImage / depth / points of a pair (pair.py), the point cloud and depth
image (pointcloud.py).  The node, the bag tool and the demo all go
through it, so a bag processed offline gets what the running node would publish.

May import: ``model``, ``camera``, ``data``.  No rclpy."""
