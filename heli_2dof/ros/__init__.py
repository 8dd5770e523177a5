"""Everything that speaks ROS 2: topics, messages, the nodes, playback and the graph launcher."""
