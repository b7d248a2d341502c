# lpr_node parameters (a ROS 2 params file). Every forestlpr configuration field is a
# parameter of the same dotted name (policy.distance_threshold, node.queue_size, ...):
#   lpr_node --ros-args --params-file config/lpr_node.yaml
#   ros2 run forestlpr_ros lpr_node --ros-args --params-file config/lpr_node.yaml
# preprocess.*, bev.* and model.* are not listed: they default to what the checkpoint was
# trained with (baked into the weights and the database; read-only). Nor is
# policy.distance_threshold: each checkpoint carries its own operating point (shipped: 2.0),
# add it here only to override that. The values below are the shipped weights' own; any
# listed value overrides the checkpoint's. Integers are fine for doubles (exclude_recent_s:
# 600). To start from the CLI's YAML instead, pass -p config_file:=config/forestlpr.yaml
# (these parameters still override). The top key is the node name ('/**' would match any
# node).
lpr_node:
  ros__parameters:
    database:
      index: flat
      hnsw_m: 32
      hnsw_ef_search: 64
      exclude_recent_s: 600.0
      exclude_recent_n: 0
      top_k: 25
      ivf_nlist: 1024
      ivf_nprobe: 16
      ivf_train_size: 50000
      search_scope: all
      threads: 1
    policy:
      ratio_test: 0.0
      ratio_min_separation_s: 30.0
      min_spacing_s: 0.0
      ratio_min_separation_m: 10.0
    verification:
      enabled: true
      candidates: 5
      rerank_top_k: 50
      rerank_cell: 1.0
      rerank_yaw_steps: 36
      rerank_max_shift: 4.0
      rerank_min_correlation: 0.1
      yaw_steps: 72
      icp_max_distance: 1.0
      icp_iterations: 30
      voxel_size: 0.3
      min_fitness: 0.3
      max_rmse: 0.5
      ground_voxel_size: 1.0
      coarse_cell: 1.0
      max_translation: 15.0
      refine_candidates: 3
      normal_radius: 1.0
      max_points: 20000
      icp_source_points: 2000
      min_points: 50
      min_correlation: 0.08
      fitness_distance: 0.3
      max_offset: 3.0
      min_contrast: 0.021
      highpass_m: 2.0
      registration: yaw
      workers: 0
    node:
      submap_topic: submap
      odom_topic: ''
      reliability: reliable
      qos_depth: 5
      queue_size: 4
      checkpoint: ''
      database_path: ''
      autosave_period_s: 0.0
      max_points: 5000000
      odom_tolerance_s: 0.5
      diagnostics_period_s: 1.0
      marker_frame: ''
      session_jump_s: 5.0
