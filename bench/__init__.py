"""lc2 benchmarks (`make bench`): medians over repeated runs, written as JSON."""
