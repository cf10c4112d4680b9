"""The router's node in the dataflow (schemas/dataflow.py): a rendezvous, no data of its own."""

from schemas.dataflow import ServiceDataflow

DATAFLOW = ServiceDataflow(
    service="router",
    summary="zenoh rendezvous (a Python session in router mode); peers then talk directly",
)
