"""Measuring disparity maps: KITTI / Middlebury error metrics (metrics.py, pure functions),
colorised disparity pictures (colorize.py) and the evaluation over a split (evaluate.py), which
compares with the OpenCV SGBM baseline of ``model/sgbm.py``.

May import: ``model``, ``camera``, ``data``, ``pipeline``.  No ROS."""
