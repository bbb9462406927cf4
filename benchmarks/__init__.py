"""commsched's benchmark suite: ``python -m benchmarks [--quick]``.

See :mod:`benchmarks.run` for what is measured and ``benchmarks/README.md`` for how to
read the table.
"""
