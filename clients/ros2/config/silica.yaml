# Parameters of silica_node (docs/ros2.md). Types matter: rclpy refuses 1 where 1.0 is declared.
silica:
  ros__parameters:
    url: "http://127.0.0.1:8000"          # the SILICA service
    api_key: ""                           # or the SILICA_API_KEY environment variable
    color_topic: "/camera/color/image_raw"
    color_transport: "raw"                # raw (sensor_msgs/Image) or compressed (CompressedImage, e.g. .../compressed)
    depth_topic: "/camera/aligned_depth_to_color/image_raw"   # registered to the colour camera
    depth_transport: "raw"                # raw (16UC1 mm / 32FC1 m) or compressedDepth (e.g. .../compressedDepth)
    info_topic: "/camera/color/camera_info"
    outputs: ["glass_mask", "fused_depth", "aligned_depth", "points", "camera_info"]   # and/or overlay
    output_prefix: "/silica"
    topics:                               # an output's own topic ("" = <output_prefix>/<output>)
      glass_mask: ""
      fused_depth: ""
      aligned_depth: ""
      points: ""
      camera_info: ""
      overlay: ""
    depth_encoding: "input"               # input, 16UC1 or 32FC1
    rectified: false                      # true: images are rectified, use CameraInfo P (distortion ignored)
    point_stride: 1                       # keep every N-th row and column in the point cloud
    point_color: "none"                   # none (x y z), overlay or image: a packed rgb field
    slop: 0.1                             # seconds: colour and depth stamps paired at most this far apart
    queue_size: 10                        # messages per topic waiting for a partner (the paper's node: 2)
    input_qos:                            # the three subscriptions (keep-last history)
      reliability: "reliable"             # reliable or best_effort (best effort loses most VGA images: docs/ros2.md)
      depth: 10
      durability: "volatile"              # volatile or transient_local
    output_qos:                           # the outputs' publishers
      reliability: "reliable"
      depth: 10                           # a sample lost on the way is repaired only while the writer keeps it
      durability: "volatile"
    image_encoding: "jpeg"                # how colour frames travel to the service: jpeg or png
    deadline_ms: 500                      # a frame not computed by then is dropped by the service (0: its default)
    fusion: "replace"                     # replace (the paper's) or fill
    diagnostics_period: 1.0               # seconds between /diagnostics messages (and reconnect tries)
    max_result_age: 1.0                   # seconds; an older result makes the diagnostics WARN
    expect:                               # WARN in the diagnostics when the service's model differs (unset: any)
      mask_threshold: 0.0
      processing_resolution: 0
      timestep: -1
