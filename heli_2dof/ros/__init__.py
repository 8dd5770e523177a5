"""Everything that speaks ROS 2: the nodes, playback, the component container and the graph launcher.

The topic contract, its messages and the parameter schema are below, in :mod:`heli_2dof.contract`."""
