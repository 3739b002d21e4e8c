rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 423997024000
  files:
  - duration:
      nanoseconds: 423997024000
    message_count: 3977
    path: mit-csail.mcap
    starting_time:
      nanoseconds_since_epoch: 1134864629895181952
  message_count: 3977
  relative_file_paths:
  - mit-csail.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1134864629895181952
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 1988
    topic_metadata:
      name: /scan
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/LaserScan
      type_description_hash: 
        RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828
  - message_count: 1988
    topic_metadata:
      name: /tf
      offered_qos_profiles: []
      serialization_format: cdr
      type: tf2_msgs/msg/TFMessage
      type_description_hash: 
        RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087
  - message_count: 1
    topic_metadata:
      name: /tf_static
      offered_qos_profiles: []
      serialization_format: cdr
      type: tf2_msgs/msg/TFMessage
      type_description_hash: 
        RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087
  version: 9
