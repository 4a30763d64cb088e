cmake_minimum_required(VERSION 3.16)
project(precontrol_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)

# The PyPI ROS wheels export *__rosidl_generator_py targets whose include paths point at the wheel build
# host (/opt/python/...), which makes CMake stop with "includes non-existent path". Point them at this
# machine's Python and NumPy headers instead.
get_property(imported_targets DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(target IN LISTS imported_targets)
  get_target_property(include_dirs ${target} INTERFACE_INCLUDE_DIRECTORIES)
  if(include_dirs AND include_dirs MATCHES "/opt/python/")
    set_target_properties(${target} PROPERTIES
      INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
  endif()
endforeach()

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ActionBatch.msg"
  "msg/Embedding.msg"
  "msg/EmbeddingBatch.msg"
  "msg/EnvStep.msg"
  "msg/ImageBatch.msg"
  "msg/PolicyWeights.msg"
  "msg/RolloutChunk.msg"
  "msg/TokenBatch.msg"
  "msg/TrainingMetrics.msg"
  DEPENDENCIES std_msgs sensor_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
