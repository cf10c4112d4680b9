"""CBF-QP safety filter: keeps the follower at least ``d_min`` from the target (see ``cbf``)."""
