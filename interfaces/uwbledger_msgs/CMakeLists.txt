cmake_minimum_required(VERSION 3.8)
project(uwbledger_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

# msg/Roles.msg is byte-identical to uwbledger.ros2.msgs.ROLES_MSG (tested)
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Roles.msg"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
