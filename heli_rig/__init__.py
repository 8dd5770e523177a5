"""The rig: a data-acquisition card behind one backend interface, its emulator, and the
protective logic of a driver that commands real motors (docs/rig.md).

Core code: no rclpy.  :mod:`heli_rig.backend` (the interface, the ``quanser_hil`` backend and
the encoder conversion), :mod:`heli_rig.emulator` (an emulator of the HIL API driven by the
plant model of :mod:`heli_sim`), :mod:`heli_rig.safety` (arming, e-stop, soft stops and the
protective limits).
"""
