# silica_node with the parameter names of the paper authors' node (rtarun1/Silica, config/params.yaml) and
# their values, plus the one thing this node needs that theirs did not: the service's URL. The model runs in
# the service, so its parameters here are compared with the service's model (threshold, processing_res,
# timestep: WARN in /diagnostics when they differ) or reported as the service's choice (the others).
# ros2 launch silica_ros paper.launch.py url:=http://gpu-host:8000   (docs/ros2.md)
/silica_node:
  ros__parameters:
    url: "http://127.0.0.1:8000"          # the SILICA service (the only new line)
    pretrained_model_name_or_path: "silica-mirage/silica-v1-0"   # the service's --model
    enable_xformers: true                 # the service's
    threshold: 0.5                        # -> expect.mask_threshold
    processing_res: 512                   # -> expect.processing_resolution
    timestep: 999                         # -> expect.timestep
    seed: 42                              # the service's (one step, no noise)
    pc_step: 4                            # -> point_stride
    rgb_topic_in: "/camera1/camera1/color/image_raw"                      # -> color_topic
    depth_topic_in: "/camera1/camera1/aligned_depth_to_color/image_raw"   # -> depth_topic
    camera_info_topic: "/camera1/camera1/color/camera_info"               # -> info_topic
    rgb_topic_out: "image_glass"          # -> the overlay output's topic
    depth_topic_out: "depth_glass"        # -> the fused_depth output's topic
    pointcloud_topic_out: "points_glass"  # -> the points output's topic, coloured from the overlay
