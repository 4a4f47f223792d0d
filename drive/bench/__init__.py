"""Benchmarks behind ``amdrive bench ...`` (suites live here, the CLI modules stay thin)."""
