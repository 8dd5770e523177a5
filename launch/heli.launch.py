"""Launch the heli_2dof node graph (docs/design.md section 5) with a full ROS 2 Jazzy install.

    ros2 launch heli_2dof heli.launch.py bag:=out/run1
    ros2 launch heli_2dof heli.launch.py controller:=lqr_controller config:=/abs/path/my.yaml bag:=out/lqr

Nodes: plant_sim, reference, fault_injector, one controller (launch argument ``controller``:
adaptive_controller | lqr_controller) and the recorder (launch argument ``bag``, required:
the bag directory, relative to the working directory).  Every node reads the same
parameter file (``--params-file``): launch argument ``config``, a file name in the
package's ``share/heli_2dof/config`` (default ``realtime.yaml``, the sampled-data design) or an absolute path.  All
nodes but plant_sim, which publishes ``/clock``, run with ``use_sim_time: true``.

The controllers read ``param_set`` (the nominal model they know) from their own section; the
node's default is ``paper``.  ``heli run`` fills it in from ``plant_sim.param_set`` when the
section has none, so the packaged configs state it in both controller sections and the two
ways of starting the graph build the same controller.

The ``launch`` and ``launch_ros`` packages come with a ROS 2 install (they are not in this
project's virtual environment), so they are imported inside
:func:`generate_launch_description` only, as is the package's controller list
(:data:`heli_2dof.registry.CONTROLLER_NODES`).  Without ``ros2`` use ``heli run``.
"""


def generate_launch_description():
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument
    from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
    from launch_ros.actions import Node
    from launch_ros.substitutions import FindPackageShare

    from heli_2dof.registry import CONTROLLER_NODES  # the installed package's controller nodes

    config = LaunchConfiguration("config")
    controller = LaunchConfiguration("controller")
    bag = LaunchConfiguration("bag")
    # os.path.join semantics: an absolute `config` replaces the share directory.
    params_file = PathJoinSubstitution([FindPackageShare("heli_2dof"), "config", config])
    sim_time = {"use_sim_time": True}

    def node(executable, *parameters, name=None):
        return Node(package="heli_2dof", executable=executable, name=name, output="screen",
                    emulate_tty=True, parameters=[params_file, *parameters])

    return LaunchDescription([
        DeclareLaunchArgument("config", default_value="realtime.yaml",
                              description="parameter file: a name in share/heli_2dof/config or an absolute path"),
        DeclareLaunchArgument("controller", default_value=CONTROLLER_NODES[0], choices=list(CONTROLLER_NODES),
                              description="which controller node to run"),
        DeclareLaunchArgument("bag", description="bag directory the recorder writes (must not exist or be empty)"),
        node("plant_sim"),
        node("reference", sim_time),
        node("fault_injector", sim_time),
        # The node name must match the controller's section of the parameter file.
        node(controller, sim_time, name=controller),
        node("recorder", sim_time, {"bag": bag}),
    ])
