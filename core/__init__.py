"""The floor: the capture contract and the science every stage shares.

Errors, files and formats (the one reader and writer of each on-disk format), the
capture, cameras, ray casting, the linear-image format, RAW development, the near
field, `reflect/` (the forward math of the seed) and `inverse/` (the estimators, no
file I/O). It imports nothing from `stages`, `calib` or `pipeline`
(tests/test_layers.py walks the imports).
"""
