"""Benchmark harness: episodes for planners x road types x densities, records, summaries."""
