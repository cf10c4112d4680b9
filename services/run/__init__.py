"""`safefollow run` and `safefollow up`: launch the stack, fly, record, measure, report."""
