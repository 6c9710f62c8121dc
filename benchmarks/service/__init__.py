"""The service benchmark's parts (``benchmarks.bench_service`` runs them)."""
