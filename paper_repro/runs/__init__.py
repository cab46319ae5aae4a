"""Runs: training, closed-loop evaluation, latency benchmarks and videos (imports ``core``
and ``robot``)."""
