"""Measuring disparity maps: KITTI / Middlebury error metrics (metrics.py, pure functions), the
OpenCV SGBM baseline (sgbm.py), colorised disparity pictures (colorize.py) and the evaluation over
a split (evaluate.py).

May import: ``model``, ``camera``, ``data``, ``pipeline``.  No ROS."""
