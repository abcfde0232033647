"""Benchmarks and figures (`qspm bench ...`, `qspm aspect plot`): tooling, installed with the
`bench` extra (`pip install qspm[bench]`, which ./run and ./test install). No service imports
this package; it imports the runtime packages to measure them."""
