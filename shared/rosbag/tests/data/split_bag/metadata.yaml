rosbag2_bagfile_information:
  version: 5
  storage_identifier: mcap
  duration:
    nanoseconds: 600000000
  starting_time:
    nanoseconds_since_epoch: 1317049200000000000
  message_count: 25
  topics_with_message_count:
    - topic_metadata:
        name: /tf_static
        type: tf2_msgs/msg/TFMessage
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 1
    - topic_metadata:
        name: /camera/left/camera_info
        type: sensor_msgs/msg/CameraInfo
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 5
    - topic_metadata:
        name: /camera/right/camera_info
        type: sensor_msgs/msg/CameraInfo
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 5
    - topic_metadata:
        name: /camera/left/image_rect
        type: sensor_msgs/msg/Image
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 5
    - topic_metadata:
        name: /camera/right/image_rect
        type: sensor_msgs/msg/Image
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 4
    - topic_metadata:
        name: /lidar/points
        type: sensor_msgs/msg/PointCloud2
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 5
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - split_bag_0.mcap
    - split_bag_1.mcap
