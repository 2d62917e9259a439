# stereowide_ros node parameters:
#   ros2 run stereowide_ros node --ros-args --params-file config/params.yaml
/**:
  ros__parameters:
    max_disparity: 128              # D; live-tunable, same weights for any D
    weights: ""                     # "" = the shipped S7 + learned checkpoint
    device: "auto"                  # cpu / cuda / cuda:N / auto (CUDA absent -> CPU, with a warning)
    approximate_sync: false
    approximate_sync_tolerance_seconds: 0.0
    queue_size: 5
    subpixel: false
    lr_check: false
    confidence_threshold: 0.0
    publish_confidence: false
    downscale: 1                    # 2 = match at half resolution (disparity scaled back to full size)
    use_compile: true               # torch.compile the fused correlation kernel (first frame is slow)
    native_kernel: true             # CPU: C correlation kernel, built with gcc on first use (torch fallback)
    memory_budget_mb: 512.0
