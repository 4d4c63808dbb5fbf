"""The pipeline's stages, each a module with one entry function `run(...)`."""
