"""Benchmarks (`python -m hmg bench`, `make bench`): collection and the stepping expert's build
(`simulation`), the window cache against HDF5 (`data`), training throughput (`train`) and batched
motion completion (`rollout`)."""
