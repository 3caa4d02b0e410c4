"""Benchmarks (`python -m hmg bench`, `make bench`): collection and the stepping expert's build
(`simulation`), the window cache against HDF5 (`data`), training throughput (`train`) and batched
motion completion (`rollout`); the window cache's build over whole directories (`stream`: `python -m hmg
bench-stream DIR ...`, `make bench-stream`); and the paper scale on one GPU (`gpu`: `python -m hmg gpu-check`,
`make gpu-check`)."""
