# vift_node parameters: ros2 run vift_ros vift_node --ros-args --params-file config/vift.yaml
# Every key is a declared parameter (see README, section "node"); values shown are the defaults.
# Integers are accepted for float parameters, but a list must not mix integers and floats (rcl refuses it).
vift_node:
  ros__parameters:
    model_path: default          # packaged model; a checkpoint path; or 'random' (tests/benchmarks only)
    device: auto                 # auto | cpu | cuda
    num_threads: 0               # torch CPU threads, 0 = torch default (1 for inertial-only VIFT networks)
    precision: fp32              # fp32 | bf16 | auto (bf16 where the CPU has AMX / AVX512-BF16, or CUDA)
    image_topic: /camera/image_raw
    image_transport: raw         # raw | compressed (CompressedImage JPEG/PNG on image_topic/compressed)
    imu_topic: /imu/data
    odom_topic: /odom
    odom_frame: odom
    base_frame: base_link
    # Camera optical frame in base_link [x, y, z, qx, qy, qz, qw]; default: KITTI camera looking forward.
    camera_extrinsic: [0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5]
    # IMU frame in the body frame VIFT was trained in (x forward, y left, z up) [qx, qy, qz, qw].
    imu_orientation: [0.0, 0.0, 0.0, 1.0]
    imu_time_offset: 0.0         # [s] added to IMU stamps; negative = IMU stamps late (KITTI .mat: -0.058)
    camera_info_topic: /camera/camera_info  # '' = off; warns once when the camera differs from the model's training one
    fallback: inertial           # inertial (bridge camera drop-outs with the inertial engine) | none
    fallback_model_path: default # the inertial engine of fallback: default (packaged filter) or a checkpoint path
    image_qos: sensor_data       # sensor_data (best effort: works with any publisher) | reliable
    image_queue_depth: 5
    imu_qos: reliable            # reliable | sensor_data (needed for best-effort IMU drivers)
    imu_queue_depth: 1000
    window_size: 0               # 0 = from the checkpoint
    imu_buffer_sec: 10.0
    max_imu_wait: 0.5
    max_imu_gap: 0.05
    max_frame_gap: 0.5
    inertial_step_samples: 10    # inertial-only checkpoints: IMU sample periods per step (on the IMU stamps)
    min_frame_interval: 0.0      # skip images closer than this [s]; 0: match_frame_interval decides
    match_frame_interval: true   # thin a camera faster than the models' 10 Hz to one image in n (30 Hz: 1 in 3)
    max_queue: 5
    pose_covariance_diagonal: [0.001, 0.001, 0.001, 1.0e-05, 1.0e-05, 1.0e-05]
    twist_covariance_diagonal: [0.04, 0.04, 0.04, 0.001, 0.001, 0.001]
    warmup_covariance_scale: 100.0
    publish_tf: true
    path_max_size: 1024
    diagnostics_period: 1.0
    stale_input_timeout: 5.0
