# forestlpr_ros configuration of the shipped weights (forestlpr_ros/weights/forestlpr_cpu.pt):
# the paper's pipeline (Shen et al., CVPR 2025) with the `cpu` model preset the weights were
# trained with, and their own operating point as policy.distance_threshold. The built-in
# defaults (`forestlpr config`) are the paper's, with its larger `paper` model.
# Use with: forestlpr <command> --config config/forestlpr.yaml, or lpr_node -p config_file:=...
# (the node always takes bev and model from its checkpoint; with other weights, change them).
preprocess:
  denoise:
    enabled: true
    neighbors: 8
    std_ratio: 3.0
    method: voxel
    voxel_size: 0.5
  csf:
    method: grid
    grid_lift: 0.005
    cloth_resolution: 0.3
    rigidness: 3
    time_step: 0.65
    class_threshold: 0.5
    iterations: 500
    slope_smooth: true
    candidates: lowest
    threads: 1
  height:
    radius: 3.0
    radius_step: 1.0
    radius_max: 10.0
    method: terrain
    terrain_cell: 0.5
  crop_radius: 30.0
  h_min: 1.0
  h_max: 6.0
  min_points: 100
  max_extent: 2000.0
  min_ground_points: 10
bev:
  size: 60.0
  resolution: 0.5
  z_min: 1.0
  slice_height: 5.0
  num_slices: 1
model:
  variant: single
  stem: polar
  image_size: 120
  patch_size: 10
  embed_dim: 192
  depth: 4
  num_heads: 3
  mlp_ratio: 4.0
  levels:
  - 2
  - 3
  - 4
  output_dim: 512
  pooling: rings
  gem_p: 3.0
  whitening: true
  yaw_phases: 2
  canonical_yaw: 0
  heading_centre: true
  heading_shifts:
  - 2.0
  ring_spectrum: 0.7
  ring_spectrum_harmonics: 6
  ring_spectrum_dim: 256
  ring_spectrum_reduce: true
  side_view: 0.35
  side_view_blank_deg: 120.0
  side_view_copies: true
  side_view_dim: 768
  side_view_tokens: true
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
  distance_threshold: 2.0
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
