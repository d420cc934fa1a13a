# vift_node parameters at their defaults, generated from vift_ros/ros/params.py (NodeConfig) by
# tools/node_params.py; a test keeps it equal. Use: vift_node --ros-args --params-file config/vift.yaml
vift_node:
  ros__parameters:
    # checkpoint: 'default' (the packaged default: 'inertial', the inertial filter), another packaged model
    # ('inertial', 'vio-ekf-rendered', 'vio-rendered', 'vift-inertial') or a file path
    model_path: default
    # torch device: 'auto' (cuda if available), 'cpu' or 'cuda'
    device: auto
    # torch CPU threads for inference; 0 = torch default (all cores), 1 for inertial-only VIFT networks (too small a
    # frame to split) and with precision int8 (OpenVINO's threads run the image encoder)
    num_threads: 0
    # numeric precision of a VIFT network: 'fp32', 'bf16' (the image encoder in bfloat16, poses still float64; fast on
    # CPUs with AMX or AVX512-BF16 and on CUDA, emulated and slow elsewhere), 'int8' (the image encoder quantized by
    # NNCF on rendered frames and run by OpenVINO on the CPU; seconds to build at start) or 'auto' (the fastest
    # vift_bench measured on this CPU, if it saved a table; else bf16 where the hardware has it, else fp32; the choice
    # and why are logged). The inertial filter always runs in float64
    precision: fp32
    # sensor_msgs/Image input (mono8, rgb8, bgr8, rgba8, bgra8)
    image_topic: /camera/image_raw
    # 'raw' (sensor_msgs/Image on image_topic) or 'compressed' (sensor_msgs/CompressedImage, JPEG or PNG, on
    # image_topic/compressed)
    image_transport: raw
    # sensor_msgs/Imu input (linear_acceleration with gravity, angular_velocity)
    imu_topic: /imu/data
    # nav_msgs/Odometry output, one per processed frame after the first
    odom_topic: /odom
    # header.frame_id of the odometry (the base frame at the first frame)
    odom_frame: odom
    # child_frame_id of the odometry (REP-103: x forward, y left, z up)
    base_frame: base_link
    # pose of the camera optical frame in base_frame, [x, y, z, qx, qy, qz, qw]; default: camera at the base origin
    # looking forward (KITTI)
    camera_extrinsic: [0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5]
    # rotation of the IMU frame in the body frame VIFT was trained in (x forward, y left, z up, as KITTI OXTS), [qx,
    # qy, qz, qw]; applied to every IMU sample
    imu_orientation: [0.0, 0.0, 0.0, 1.0]
    # the camera's optical centre in the IMU frame, [x, y, z] [m, body axes: x forward, y left, z up, after
    # imu_orientation]: the filters (and the fallback) report that point's pose, not the IMU's; networks report the
    # camera's motion themselves and ignore it. 0: the camera at the IMU
    camera_position_in_imu: [0.0, 0.0, 0.0]
    # pose of base_frame in odom_frame at the first frame of every trajectory (start, ~/reset, a time jump back), [x,
    # y, z, yaw] [m, rad]; roll and pitch come from gravity where the model estimates it (the filters). All zero: odom
    # is the base frame at the first frame. ~/set_pose moves the pose later (docs/node.md#setting-the-pose)
    initial_pose: [0.0, 0.0, 0.0, 0.0]
    # added to every IMU stamp before use [s]; negative when the IMU stamps are late against the camera (KITTI .mat
    # IMU: -0.058; docs/node.md: how to measure). The inertial filter applies it itself (poses at the step stamps)
    imu_time_offset: 0.0
    # the IMU's accelerometer white noise [m/s^2/sqrt(Hz)] (Kalibr imu.yaml); 0: the checkpoint's filter value
    accelerometer_noise_density: 0.0
    # accelerometer bias random walk [m/s^3/sqrt(Hz)]; 0: the checkpoint's
    accelerometer_random_walk: 0.0
    # gyroscope white noise [rad/s/sqrt(Hz)]; 0: the checkpoint's
    gyroscope_noise_density: 0.0
    # gyroscope bias random walk [rad/s^2/sqrt(Hz)]; 0: the checkpoint's
    gyroscope_random_walk: 0.0
    # take the white-noise densities from the covariances the IMU driver fills in sensor_msgs/Imu (per-sample
    # variances: density = sqrt(variance / rate), after 50 messages); the two *_noise_density parameters win where
    # set; messages saying unknown (-1) are skipped
    imu_noise_from_message: false
    # height of the camera over the road [m] for the road-plane speed of visual-inertial filters (vio-ekf-rendered);
    # 0: the checkpoint's (KITTI's 1.65)
    camera_height: 0.0
    # sensor_msgs/CameraInfo input, optional (visual-inertial models; '' = off): warns once when the size or fx
    # differs by more than 10 % from the checkpoint's training camera (metadata 'camera'), both in /diagnostics
    camera_info_topic: /camera/camera_info
    # camera drop-outs with a model that sees images: the inertial engine run beside it that publishes on the IMU at
    # the usual frame rate, chained onto the last pose: 'inertial' (the packaged filter), a checkpoint path, or 'none'
    # (no odometry until images return); unused for a model that is itself a filter (vio-ekf-rendered)
    fallback_model_path: inertial
    # image subscription reliability: 'sensor_data' (best effort, receives from any publisher) or 'reliable'
    image_qos: sensor_data
    # image subscription KEEP_LAST depth
    image_queue_depth: 5
    # IMU subscription reliability: 'reliable' or 'sensor_data' (needed for best-effort IMU publishers)
    imu_qos: reliable
    # IMU subscription KEEP_LAST depth (covers seconds of IMU)
    imu_queue_depth: 1000
    # latents in the rolling window; 0 = the checkpoint value (32 vift-inertial, 10 VIFT); must stay 0 for the
    # inertial filter
    window_size: 0
    # IMU history kept [s]
    imu_buffer_sec: 10.0
    # longest wait for the IMU to cover an image [s, wall time]; then it is dropped
    max_imu_wait: 0.5
    # largest IMU gap interpolated across inside a frame interval [s]; larger gaps restart the window
    max_imu_gap: 0.05
    # frame interval above which the window restarts, and backwards time jump above which the trajectory restarts [s]
    max_frame_gap: 0.5
    # inertial-only models: steps per second [Hz], each a whole number of IMU sample periods counted on the IMU
    # stamps, so that a lost message shifts no later step (10: the 10 Hz frames they were trained on)
    inertial_rate: 10.0
    # models that see images: 0 matches the 0.1 s frame interval they were trained on (a faster camera is thinned to
    # one image in n, n the ratio rounded: 30 Hz, one in 3); > 0: images closer than this to the last used one are
    # skipped [s] (0.001 keeps every image)
    min_frame_interval: 0.0
    # frames waiting for inference; beyond it the oldest are dropped and the window restarts
    max_queue: 5
    # pose variance added per frame [m^2 x3, rad^2 x3] (x y z roll pitch yaw)
    pose_covariance_diagonal: [0.001, 0.001, 0.001, 1.0e-05, 1.0e-05, 1.0e-05]
    # twist variance [(m/s)^2 x3, (rad/s)^2 x3]
    twist_covariance_diagonal: [0.04, 0.04, 0.04, 0.001, 0.001, 0.001]
    # covariance multiplier while the window is filling
    warmup_covariance_scale: 100.0
    # broadcast odom_frame -> base_frame on /tf (needs tf2_ros)
    publish_tf: true
    # poses kept in ~/path
    path_max_size: 1024
    # /diagnostics publishing period [s, wall time]
    diagnostics_period: 1.0
    # an input silent this long makes /diagnostics say 'waiting for data' [s, wall time]
    stale_input_timeout: 5.0
