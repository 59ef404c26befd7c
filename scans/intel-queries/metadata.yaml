rosbag2_bagfile_information:
  version: 5
  storage_identifier: mcap
  duration:
    nanoseconds: 1292100000000
  starting_time:
    nanoseconds_since_epoch: 1379370000000
  message_count: 6593
  topics_with_message_count:
    - topic_metadata:
        name: /scan
        type: sensor_msgs/msg/LaserScan
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 46
    - topic_metadata:
        name: /odom
        type: nav_msgs/msg/Odometry
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 6547
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - intel-queries_0.mcap
  files:
    - path: intel-queries_0.mcap
      starting_time:
        nanoseconds_since_epoch: 1379370000000
      duration:
        nanoseconds: 1292100000000
      message_count: 6593
