"""Live view: the running stack in Foxglove (read-only), and the scene the recorder writes."""
