"""The conventions of a run's metrics, shared by the batched loop (which streams them) and
``heli analyze`` (:mod:`heli_2dof.analysis.metrics`, which computes them from a bag)."""

#: The two axes (columns of every (N, 2) array), in order.
AXES = ("pitch", "yaw")
#: The two voltage channels, in the order of :data:`AXES`.
CHANNELS = ("Vp", "Vy")
#: Samples before this time (s) are excluded from the error metrics: the initial transient
#: from X(0) = 0 is not tracking performance.
TRANSIENT_S = 1.0
