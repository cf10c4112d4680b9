"""The router's node in the dataflow (schemas/dataflow.py): a rendezvous, no data of its own."""

from schemas.dataflow import ServiceDataflow

DATAFLOW = ServiceDataflow(
    service="router",
    summary="zenoh router (a Python session in router mode): every service is its client",
)
