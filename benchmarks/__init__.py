"""Speed, accuracy and memory measurements; figures go to benchmarks/RESULTS.md with their command."""
