"""Benchmarks a user runs from the repository root as ``python -m benchmarks.<name>``: speed,
memory, DDS, soak and accuracy-through-the-node measurements behind the figures in README.md and
docs/.  Helpers that more than one of them needs are in ``benchmarks.common``; ``benchmarks.dev``
holds the kernel developer's tools.  Not installed with the package (setup.py leaves it out)."""
