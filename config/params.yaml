# stereowide_ros node parameters, generated from params.py by
# `python -m stereowide_ros.cli.param_docs --write` (README: Parameters).
#   ros2 run stereowide_ros node --ros-args --params-file config/params.yaml
/**:
  ros__parameters:
    # a documented set of parameters and weights: accurate (the defaults in this table),
    # balanced (a slim S4 + learned at half resolution), fast (a slim S7 + learned at a third);
    # parameters given explicitly override it (docs/performance.md, Profiles) [one of accurate,
    # balanced, fast] (read-only: set at start)
    profile: "accurate"
    # 0: off. Else the node picks the most accurate profile whose frames it computes within 1 /
    # target_rate_hz on this machine, measured on the first frames of the stream, and steps to
    # a faster one when the rate is no longer held; log and /diagnostics say which and at what
    # rate. A profile given explicitly wins (pipeline/rate.py) [0..1000] (read-only: set at
    # start)
    target_rate_hz: 0.0
    # D, the largest disparity searched (px at full resolution); the same weights serve any D
    # [1..1024]
    max_disparity: 128
    # sgm: semi-global matching on the network's cost, with its left-right check, the left-band
    # policy and hole filling (docs/design.md, Regularisation); none: the paper's raw argmax
    # [one of none, sgm]
    refine: "sgm"
    # SGM: penalty of a 1 px disparity step between neighbours (network score units) [0..64]
    sgm_p1: 10.0
    # SGM: penalty of larger disparity steps (network score units), >= sgm_p1 [0..256]
    sgm_p2: 96.0
    # SGM: aggregation directions, 4 (rows and columns) or 8 (also the diagonals) [4 or 8]
    sgm_paths: 4
    # SGM: P2 / (1 + G * intensity step) across image edges; 0 = constant P2 [0..64]
    sgm_p2_gradient: 8.0
    # SGM: publish the pixels that failed its left-right check or lie in the pinned left band
    # filled (occluded: background side; mismatched: median of 16 neighbours) as valid; false:
    # as invalid. Their confidence is 0 either way
    fill_holes: false
    # sub-pixel disparities, quantised to 1/16 px (delta_d = 1/16): with sgm, the parabola on
    # SGM's aggregated cost averaged along the surface (a bilateral filter of 7 px, 2 px in
    # disparity), aligned with the images (the shift that best matches each 9x9 window of the
    # left image with the interpolated right one, at most 0.75 px) and averaged again; with
    # none, the parabola on the network's scores; false: integers (delta_d = 1)
    subpixel: true
    # refine: none only: invalidate pixels failing the left-right check of the raw volume (sgm
    # always runs its own)
    lr_check: false
    # invalidate pixels whose calibrated confidence (the probability that the disparity is
    # within 3 px; weights with a trust model, such as every profile's, and refine: sgm) is
    # lower; 0 publishes every pixel that passed SGM's checks (docs/ros.md, Which pixels to
    # trust) [0..1]
    confidence_threshold: 0.6
    # where the confidence is the network's softmax probability of the chosen disparity
    # (weights without a trust model, such as your own before you fit one, and refine: none):
    # invalidate pixels below this; 0 = off [0..1]
    softmax_threshold: 0.05
    # also publish the confidence (32FC1) on stereo/disparity/confidence
    publish_confidence: false
    # also publish depth on stereo/depth (32FC1, metres, Z = f T / d, NaN unknown; REP 118);
    # needs camera_info
    publish_depth: false
    # stereo/depth encoding (REP 118): 32FC1 metres, NaN unknown; 16UC1 millimetres, 0 unknown,
    # depths beyond 65.535 m also 0 (saturated pixels are invalid, never wrapped) [one of
    # 32FC1, 16UC1]
    depth_encoding: "32FC1"
    # also publish an organised PointCloud2 on stereo/points2 (x, y, z in the left optical
    # frame, + rgb for colour input; NaN where invalid), as stereo_image_proc's
    # point_cloud_node; needs camera_info
    publish_points: false
    # stereo/points2: publish the cloud of every n-th disparity frame only (the first, then
    # every n-th; disparity and depth still go out for every frame); 1 = every frame [1..1000]
    points_every_n: 1
    # stereo/points2: every k-th row and column only, still organised (ceil(H / k) x ceil(W /
    # k) points, about 1/k^2 of the bytes); 1 = every pixel [1..64]
    points_stride: 1
    # points2: points deeper than this (Z, metres) are NaN; 0 = no limit [0..100000]
    max_range: 0.0
    # arithmetic of the network: fp32, bf16, int16 (fp32 features, the learned correlation's
    # CPU kernel in int16 with exact int32 sums), int8 (the siamese towers' inner convolutions
    # in int8 and the int16 correlation; CPU only), or auto = bf16 features where the CPU has
    # AMX or AVX-512 BF16 (half precision on CUDA), int8 towers on other x86 CPUs, and the
    # int16 correlation on x86 CPUs without AMX (so bf16+int16 on AMD Zen 4, int8+int16 on AVX2
    # / AVX-512 without BF16), else fp32; errors change by at most 0.19 points (bf16,
    # bf16+int16) / 0.04 points (int16); int8 moves the mean > 3 px by at most 0.06 points
    # (docs/accuracy.md, Precision) [one of fp32, bf16, int16, int8, auto]
    precision: "auto"
    # match at 1/downscale resolution for CPU-bound robots; disparity scaled back to full size,
    # delta_d x downscale [1..8]
    downscale: 1
    # pair left/right images with message_filters' ApproximateTime policy (best match within
    # queue_size, no image reused); default: exact stamps
    approximate_sync: false
    # approximate sync: the largest stamp difference in a pair; must be > 0 with it [0..10]
    approximate_sync_tolerance_seconds: 0.0
    # unmatched images kept per side while waiting for their partner [1..100]
    queue_size: 5
    # raw: subscribe to sensor_msgs/Image on stereo/{left,right}/image_rect; compressed: to
    # sensor_msgs/CompressedImage (JPEG / PNG, image_transport's compressed format) on
    # stereo/{left,right}/image_rect/compressed, decoded on intake [one of raw, compressed]
    # (read-only: set at start)
    input_transport: "raw"
    # rectify both images from their camera_info (K, D, R, P; plumb_bob, rational_polynomial,
    # equidistant) before matching, as image_proc's rectify node; outputs then refer to the
    # rectified left camera P; pairs without camera_info are rejected
    rectify: false
    # every this many published frames, estimate the vertical misalignment of the rectified
    # pair from sparse matches (/diagnostics calibration status: WARN from 0.5 px); 0 = off
    # [0..100000]
    calibration_check_period: 30
    # period of the DiagnosticArray on /diagnostics [0.1..60] (read-only: set at start)
    diagnostics_period_seconds: 1.0
    # /diagnostics: WARN when images arrive but nothing was published for this long, ERROR when
    # every pair in this time was rejected [0.1..3600]
    diagnostics_stall_seconds: 5.0
    # checkpoint file; empty = the shipped S7 + learned weights (read-only: set at start)
    weights: ""
    # cpu, cuda, cuda:N or auto; CUDA requested but absent falls back to the CPU with a warning
    # (read-only: set at start)
    device: "auto"
    # torch.compile the torch correlation kernels (the first frame of a new size is slow)
    # (read-only: set at start)
    use_compile: true
    # CPU: the C kernels for this CPU's instruction set (built at install, else with the system
    # compiler on first use; the torch correlation and numpy SGM with a warning where none
    # builds); false: torch's correlation, the C SGM still (read-only: set at start)
    native_kernel: true
    # row-chunk memory budget of the correlation (MB) [16..65536]
    memory_budget_mb: 512.0
    # share of max_disparity also searched beyond it: a surface nearer than D reaches (true
    # disparity up to D x (1 + range_guard)) matches there and is published invalid instead of
    # at a wrong, farther disparity; 0 = off (docs/ros.md, Which pixels to trust) [0..1]
    range_guard: 0.25
    # px of each image mirrored around it for the siamese towers, so that the border rows and
    # columns see image-like context rather than zero padding (chosen on the train split:
    # docs/accuracy.md, Image borders); 0: zero padding [0..256]
    border_context: 16
