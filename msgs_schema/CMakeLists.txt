cmake_minimum_required(VERSION 3.16)
project(av_msgs)

# The ROS build tools come as wheels installed in the same Python environment (a venv) as the
# interpreter that builds this package; search that prefix first.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)
execute_process(
  COMMAND "${Python3_EXECUTABLE}" -c "import sys; print(sys.prefix)"
  OUTPUT_VARIABLE AV_MSGS_PYTHON_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
list(PREPEND CMAKE_PREFIX_PATH "${AV_MSGS_PYTHON_PREFIX}")
# ament's resource index (which typesupports exist) is looked up through this variable.
if(DEFINED ENV{AMENT_PREFIX_PATH})
  set(ENV{AMENT_PREFIX_PATH} "${AV_MSGS_PYTHON_PREFIX}:$ENV{AMENT_PREFIX_PATH}")
else()
  set(ENV{AMENT_PREFIX_PATH} "${AV_MSGS_PYTHON_PREFIX}")
endif()

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Observation.msg"
  "msg/AccelCmd.msg"
  "msg/RosterEntry.msg"
  "msg/FleetRoster.msg"
  "msg/FleetState.msg"
  "msg/RampVehicle.msg"
  "msg/RoadsideView.msg"
  "srv/LoadPolicy.srv"
  DEPENDENCIES builtin_interfaces std_msgs
)

# The ROS wheels export their *__rosidl_generator_py targets with the include dirs of the
# machine that built them (/opt/python/cp311-cp311/...). Point them at this interpreter's.
get_property(imported_targets DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(target IN LISTS imported_targets)
  if(target MATCHES "__rosidl_generator_py$")
    set_target_properties(${target} PROPERTIES
      INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
