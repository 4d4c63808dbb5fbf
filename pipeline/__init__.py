"""Photo-to-BRDF measurement pipeline: the roof. The command line (`python -m pipeline`),
the run chain, the report, the scorer and the exports, over the stages and calib, which
stand on `core`. Nothing imports this package except the benchmarks and the tests."""

__version__ = "0.1.0"
