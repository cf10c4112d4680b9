"""Lock-step (no I/O) closed-loop demo of the follower and the CBF safety filter."""
