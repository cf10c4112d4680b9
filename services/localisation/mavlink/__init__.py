"""``safefollow service localisation --source mavlink``: positions from a real MAVLink feed.

Pure core (no I/O, time passed in): :mod:`.converter` (MAVLink message -> PoseEstimate in the
one local NED frame about a configured geodetic origin) with its :mod:`.settings`, the frames
of :mod:`.geometry`, the sender clocks of :mod:`.clock`, the jump gate of :mod:`.gate` and the
per-datagram parser of :mod:`.datagram`. Shell: :mod:`.config` (the service config),
:mod:`.reader` (the pymavlink connection), :mod:`.service` (the run loop) and :mod:`.cli`.

Nothing is imported here, so the core loads without zenoh.
"""
