"""The contract shared by the simulation, the nodes and the analysis (docs/design.md section 5).

Topic names and types (:mod:`.topics`), the messages and per-sample layouts of those topics
(:mod:`.messages`), every node section's parameter schema (:mod:`.params`) and the real-time
settings' parameters (:mod:`.realtime`).  Below heli_2dof.sim, heli_2dof.analysis and
heli_2dof.ros, which all read it; it imports none of them, and no rclpy.
"""
