"""``safefollow bench``: benchmarks, each against a floor measured in the same run.

``cli`` is the command (``main(argv) -> int``); one module per bench (``qp``, ``codec``, ``hop``
with its child process ``echo``, ``e2e``, ``scale``, ``lockstep``) and the shared statistics,
tables and machine description in ``common``. See docs/benchmarks.md.
"""
