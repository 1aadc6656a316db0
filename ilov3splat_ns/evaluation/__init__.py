"""Semantic evaluation (docs/method.md §7) shared by `ns-eval`, the standalone evaluators and the benchmark runner."""
