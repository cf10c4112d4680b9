"""The localisation adapters' node in the dataflow (schemas/dataflow.py): one process per source
(``localisation-gps``, ``-mocap``, ``-uips``; ``--source mavlink`` reads MAVLink, not truth)."""

from schemas.dataflow import Port, ServiceDataflow
from schemas.topics import POSE, TRUTH

DATAFLOW = ServiceDataflow(
    service="localisation",
    summary="sensing model per source (rate, latency, noise, dropouts, range), or a real feed",
    inputs=(Port(TRUTH, "every sample, buffered", "simulated sources only"),),
    outputs=(
        Port(
            POSE,
            "at each sample's delivery time (gps 10 Hz, mocap 120 Hz, uips 16 Hz)",
            "stamped when the position was true",
        ),
    ),
)
