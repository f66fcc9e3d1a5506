rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    flexobs.recorder: '{"bag": "/tmp/tmp.wqmaD4B3qF/semicircle_3s", "duration_s":
      13.962267397, "lost": 0, "messages": 15010, "topics": {"/flexobs/applied_torques":
      {"lost": 0, "publishers": 1, "recorded": 1501, "type": "sensor_msgs/msg/JointState"},
      "/flexobs/curvatures": {"lost": 0, "publishers": 1, "recorded": 1501, "type":
      "flexobs_msgs/msg/CurvatureArray"}, "/flexobs/estimator_status": {"lost": 0,
      "publishers": 1, "recorded": 1501, "type": "flexobs_msgs/msg/EstimatorStatus"},
      "/flexobs/joint_angles": {"lost": 0, "publishers": 1, "recorded": 1501, "type":
      "sensor_msgs/msg/JointState"}, "/flexobs/joint_states": {"lost": 0, "publishers":
      1, "recorded": 1501, "type": "sensor_msgs/msg/JointState"}, "/flexobs/measured_torques":
      {"lost": 0, "publishers": 1, "recorded": 1501, "type": "sensor_msgs/msg/JointState"},
      "/flexobs/state": {"lost": 0, "publishers": 1, "recorded": 1501, "type": "flexobs_msgs/msg/FlexState"},
      "/flexobs/tip_pose": {"lost": 0, "publishers": 1, "recorded": 1501, "type":
      "geometry_msgs/msg/PoseWithCovarianceStamped"}, "/flexobs/truth": {"lost": 0,
      "publishers": 1, "recorded": 1501, "type": "flexobs_msgs/msg/FlexState"}, "/flexobs/truth/tip_pose":
      {"lost": 0, "publishers": 1, "recorded": 1501, "type": "geometry_msgs/msg/PoseStamped"}}}'
  duration:
    nanoseconds: 4305184705
  files:
  - duration:
      nanoseconds: 4305184705
    message_count: 15010
    path: semicircle_3s.mcap
    starting_time:
      nanoseconds_since_epoch: 1797503612900958648
  message_count: 15010
  relative_file_paths:
  - semicircle_3s.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1797503612900958648
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 1501
    topic_metadata:
      name: /flexobs/applied_torques
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: best_effort
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 1501
    topic_metadata:
      name: /flexobs/curvatures
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: best_effort
      serialization_format: cdr
      type: flexobs_msgs/msg/CurvatureArray
      type_description_hash: 
        RIHS01_e98d9c029deea02119d6cc2b34b258f4a9e1af7acd2c9cfa06968c26e5675a7c
  - message_count: 1501
    topic_metadata:
      name: /flexobs/joint_angles
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: best_effort
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 1501
    topic_metadata:
      name: /flexobs/measured_torques
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: best_effort
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 1501
    topic_metadata:
      name: /flexobs/truth
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: flexobs_msgs/msg/FlexState
      type_description_hash: 
        RIHS01_da498196592c8804f924563054650f867159e05c4e122f487d2859e4f8d86172
  - message_count: 1501
    topic_metadata:
      name: /flexobs/truth/tip_pose
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  - message_count: 1501
    topic_metadata:
      name: /flexobs/estimator_status
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: flexobs_msgs/msg/EstimatorStatus
      type_description_hash: 
        RIHS01_d499a7065ae28e94d0607250fbb2fdae2466d036f61531bcc72599b62d8ed397
  - message_count: 1501
    topic_metadata:
      name: /flexobs/joint_states
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 1501
    topic_metadata:
      name: /flexobs/state
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: flexobs_msgs/msg/FlexState
      type_description_hash: 
        RIHS01_da498196592c8804f924563054650f867159e05c4e122f487d2859e4f8d86172
  - message_count: 1501
    topic_metadata:
      name: /flexobs/tip_pose
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: geometry_msgs/msg/PoseWithCovarianceStamped
      type_description_hash: 
        RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e
  version: 9
