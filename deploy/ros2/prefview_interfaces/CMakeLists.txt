cmake_minimum_required(VERSION 3.8)
project(prefview_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(sensor_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Heartbeat.msg"
  "srv/Control.srv"
  DEPENDENCIES builtin_interfaces sensor_msgs
)

ament_package()
