"""The live view's node in the dataflow (schemas/dataflow.py): read-only, no runtime (no
liveliness token, no status, no fault input), so starting it never touches a flight."""

from schemas.dataflow import EVERYTHING, Port, ServiceDataflow

DATAFLOW = ServiceDataflow(
    service="view",
    summary="Foxglove WebSocket server of the running stack (read-only)",
    inputs=(Port(EVERYTHING, "every sample", "decoded by its schema id"),),
    runtime=False,
)
