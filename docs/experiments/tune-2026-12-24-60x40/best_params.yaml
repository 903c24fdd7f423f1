acquisition:
  stride: 2
  min_depth_m: 0.3
  max_depth_m: 8.0
  flying_pixel_threshold_m: 0.1
bilateral:
  kernel_size: 7
  sigma_space_px: 5.0
  sigma_range_mm: 20.0
  implementation: opencv
self_filter:
  primitive: boxes
  n_slices: 6
  link_padding_m: 0.05
  cylinder_padding_m: 0.05
  near_clip_m: 0.05
  sdf_threshold_m: 0.03
  mode: both
background:
  k: 1
  d_th_m: 0.1
  lambda_frames: 10
  v_th: 0.05
workspace: null
grizzly:
  method: spheres
  sphere_radius_m: 0.02
  n_boxes: 64
  voxel_m: 0.01
rock_segmentation:
  voxel_m: 0.012
  eps_m: 0.02
  min_points: 4
  split_crease_m: 0.008
  split_scale_m: 0.045
  split_cell_m: 0.015
  split_smoothing_m: 0.01
  split_min_part_m2: 0.0034
  min_cluster_points: 70
  min_top_m: 0.065
  min_extent_m: 0.08
  max_extent_m: 1.5
image_segmentation:
  input_size: null
  confidence_threshold: null
  rois: []
  model: ''
  runtime: onnxruntime-int8
  mask_threshold: 0.5
  min_mask_area_px: 60
  mask_erosion_px: 1
  fusion_distance_m: 0.15
  confirm_below: 0.0
  min_rock_points: 10
  inference: async
  min_interval_s: 0.5
  worker_nice: 10
pose_generation:
  generator: surface
  sources:
  - pcl
  - img
  normal_radius_m: 0.03
  normal_max_neighbours: 30
  cluster_eps: 0.03
  normal_weight_m: 0.2
  cluster_min_points: 8
  min_cluster_points: 10
  theta_soft_rad: 0.5618
  theta_hard_rad: 0.3618
  centroid_region_fraction: 0.5
reachability:
  position_tolerance_m: 0.005
  axis_tolerance_rad: 0.02
  approach_length_m: 0.25
  approach_radius_m: 0.04
  approach_contact_m: 0.05
  approach_min_points: 10
prioritisation:
  lambda_distance: 1.0
  lambda_temporal: 2.0
  lambda_volume: 3.0
  lambda_last_visited: 5.0
  lambda_support: 0.0
  support_line_radius_m: 0.02
  support_contact_m: 0.02
  support_clip_m: 0.1
  t_max: 15
  distance_epsilon_m: 0.001
  redundancy_distance_m: 0.05
  track_distance_m: 0.05
reposition:
  enabled: true
  rule: topple
  contact_depth_share: 0.25
  stroke_share: 1.0
  min_stroke_m: 0.05
  max_stroke_m: 0.3
  standoff_m: 0.05
  band_m: 0.02
  min_height_m: 0.06
  persist_frames: 5
plausibility:
  enabled: true
  joint_limit_margin_rad: 0.1
  joint_speed_factor: 1.5
  principal_point_tolerance: 0.25
  min_valid_depth_share: 0.01
  depth_scale_tolerance: 0.25
  robot_model_miss_share: 0.02
  robot_model_clear_frames: 3
  robot_model_margin_at_1m_m: 0.02
