"""The network and everything that turns a pair into disparity: the siamese towers (siamese.py),
the correlations (correlation.py) and their native kernels (native/), the readout, SGM and
sub-pixel steps (readout.py, sgm.py, subpixel.py, photometric.py), the calibrated confidence
(trust.py) and the OpenCV SGBM it consults, also the baseline every benchmark compares with
(sgbm.py), checkpoints (checkpoint.py), the public ``StereoMatcher`` (matcher.py) and the
allocator setting for inference (memory.py).

The bottom layer: imports nothing else of the package."""
