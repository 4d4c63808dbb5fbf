"""Photo-to-BRDF measurement pipeline: the command line, the capture contract and the shared math."""

__version__ = "0.1.0"
