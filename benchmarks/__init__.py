"""Benchmarks of bssrdf-jax on its public API only.

Each module measures one thing and owns one section of ``docs/benchmarks.md``.  Tiers:
``--smoke`` (the smallest case of each, seconds; a slow-tier test runs it so no script breaks
unseen), ``--quick`` (the README's figures, <= 15 minutes on 2 cores) and ``--full`` (the figures of
docs/validation.md).  Every result file records its commit, tier, settings and machine.

    python -m benchmarks --quick          # all, then docs/benchmarks.md
    python -m benchmarks --smoke --out /tmp/b
    python -m benchmarks.render --quick   # one
"""
