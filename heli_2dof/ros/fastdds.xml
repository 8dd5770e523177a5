<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS defaults of heli_2dof's processes (heli_2dof/ros/middleware.py; docs/nodes.md,
  "Middleware settings").  ROS 2 QoS (reliability, history, depth, durability) still comes
  from each publisher and subscription; rmw_fastrtps sets it over these defaults.

  nackSupressionDuration: a reliable writer restarts a per-reader timer on every sample it
  sends, and with the default of 0 each restart wakes the participant's event thread, about
  four wake-ups per control sample per process.  With 10 ms the timer restarts at most every
  10 ms; a NACK for a sample younger than that is answered when the timer ends, 10 ms later
  at most.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="heli_2dof_writer" is_default_profile="true">
    <times>
      <nackSupressionDuration>
        <sec>0</sec>
        <nanosec>10000000</nanosec>
      </nackSupressionDuration>
    </times>
  </data_writer>
</profiles>
