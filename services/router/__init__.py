"""Rendezvous router: the one address every host needs to know (a zenoh session in router mode)."""
