"""The parts of the vision benchmark; ``benchmarks/bench_vision.py`` runs them (see its docstring)."""
